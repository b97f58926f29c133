"""Guidewire harness benchmark: steps/s and point queries/s of an 80-segment wire in the BraVa
whole-brain scene, both collision modes, next to CathSim's low_tort phantom with the same wire
(plain MuJoCo, its own contacts), measured in the same run.

    .venv/bin/python tools/bench_harness.py [--steps 3000] [--wire 0.014] [--repeats 2]
        [--device cpu|cuda:0] [--wires K] [--cache DIR] [--json OUT] [--timestep S] [--cases query,cathsim]

Cases (each in this process, interleaved over ``--repeats``):

* ``ours native``: ``vascsim.scenario.run_scenario`` on the BraVa scene (drive to the farthest
  reachable end; MuJoCo's contacts with the wall proxies, the monitor reporting every step);
* ``ours query``: the same with MuJoCo's wall contacts off and the monitor's penalty response
  from the Warp queries (the mode whose target is faster than real time);
* ``ours bare``: plain ``mj_step`` of the BraVa scene with the wire pushed, no monitor;
* ``cathsim``: CathSim's ``low_tort.xml`` (556 convex hulls) with the same wire attached by
  ``MjSpec.attach`` and pushed at the same speed, plain ``mj_step``.

``--device cuda:0 --wires K`` adds ``batch``: K copies of the wire stepped on the CPU (MuJoCo)
with one Warp query launch per step for all their points on the GPU (``MonitorBatch``). That
path is written for the GPU but only run on the CPU here (``--device cpu --wires K`` exercises
the same code).

The scene is built once into ``--cache`` (default: the system temp folder) and reused.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(ROOT))


def build_brava(cache: Path, wire: str) -> Path:
    """The BraVa whole-brain scene with ``wire`` (MJCF only), built once."""
    d = cache / f"vascsim_bench_brava_{wire}"
    if (d / "scene.xml").is_file() and (d / "vessel.npz").is_file():
        return d
    from recon.graph_io import read_graph
    from scenes.build import build_scene

    tmp = Path(tempfile.mkdtemp(prefix=d.name + ".", dir=cache))
    t0 = time.perf_counter()
    g = read_graph(DATA / "brava" / "P1_whole_brain_BraVa.swc")
    build_scene(g, None, tmp, formats=("mjcf",), wire=wire)
    print(f"[bench] built the BraVa scene in {time.perf_counter() - t0:.1f} s -> {d}", file=sys.stderr)
    if d.exists():
        import shutil

        shutil.rmtree(d)
    os.replace(tmp, d)
    return d


def cathsim_model(wire_name: str, scene_xml: Path):
    """CathSim's low_tort phantom with the same wire, the same options and wall contact parameters
    as our scene (read back from our compiled scene), pushed along +y from 15 mm before the origin."""
    import mujoco

    from scenes.guidewire import guidewire_spec, wire_preset
    from vascsim.scenario import wire_tip_contact

    ours = mujoco.MjModel.from_xml_path(str(scene_xml))
    wall = np.nonzero(ours.geom_user[:, 0] == 1)[0]
    src = DATA / "cathsim-low-tort" / "low_tort.xml"
    spec = mujoco.MjSpec.from_file(str(src))
    spec.meshdir = str((src.parent / "meshes").resolve())
    o = spec.option
    o.timestep, o.integrator, o.solver = ours.opt.timestep, ours.opt.integrator, ours.opt.solver
    o.iterations, o.ls_iterations, o.tolerance, o.cone = (ours.opt.iterations, ours.opt.ls_iterations,
                                                         ours.opt.tolerance, ours.opt.cone)
    o.gravity = ours.opt.gravity.tolist()
    w = int(wall[0])
    for geom in spec.geoms:
        if geom.name == "visual":
            continue
        geom.contype, geom.conaffinity = int(ours.geom_contype[w]), int(ours.geom_conaffinity[w])
        geom.solref, geom.solimp = ours.geom_solref[w].tolist(), ours.geom_solimp[w].tolist()
        geom.friction = ours.geom_friction[w].tolist()
        geom.condim = int(ours.geom_condim[w])
    wire = wire_preset(wire_name)
    L = wire.length_mm * 1e-3
    frame = spec.worldbody.add_frame(name="wire_mount", pos=[0.0, -(L - 0.015), 0.0],
                                     quat=[np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])
    spec.attach(guidewire_spec(wire, tip_contact=wire_tip_contact(ours)), frame=frame, prefix="wire/")
    return spec.compile()


def plain_push(model, steps: int, speed: float) -> dict:
    import mujoco

    data = mujoco.MjData(model)
    a = model.actuator("wire/wire_push").id
    data.ctrl[a] = speed
    ncon = 0
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
        ncon += data.ncon
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"steps_per_second": steps / wall, "cpu_steps_per_second": steps / cpu, "mean_contacts": ncon / steps,
            "stable": bool(np.all(np.isfinite(data.qpos)))}


def harness_case(scene, mode: str, steps: int, speed: float) -> dict:
    from vascsim.navigation import DriveParams
    from vascsim.scenario import run_scenario

    # navigation as in `vascsim harness`, but it never gives up (the figure is a rate, not a reach)
    res = run_scenario(scene, mode=mode, steps=steps,
                       drive=DriveParams(push_speed_m_s=speed, settle_steps=100, max_retries=10 ** 9))
    s = res.summary
    # a rate measured on a wire that does not move says little: the tip's progress along the route
    # over the run's second half (issue 21: the P1 tip sat at 36.5 mm for the second half)
    st = res.arrays["step_s_tip_mm"]
    half = float(st[-1] - st[len(st) // 2]) if len(st) > 1 else 0.0
    return {"moving": half > 1.0, "progress_second_half_mm": round(half, 3),
            "steps_per_second": s["steps_per_second"], "cpu_steps_per_second": s["steps"] / max(s["cpu_seconds"], 1e-9),
            "point_queries_per_second": s["point_queries_per_second"],
            "points": s["points_per_query"], "steps": s["steps"], "stop_reason": s["stop_reason"],
            "progress_mm": s["progress_mm"], "max_penetration_mm": s["max_penetration_mm"],
            "p95_penetration_mm": s["p95_penetration_mm"], "time_per_step_us": s["time_per_step_us"],
            "cpu_time_per_step_us": s.get("cpu_time_per_step_us"),
            "real_time_factor": s["real_time_factor"]}


def export_batch(scene, out: Path) -> Path:
    """A small folder for the batch case on another machine (the BraVa scene is 324 MB; this is
    ~1 MB): ``vessel.npz`` with the lumen arrays only and ``wire.mjb``, the query-mode wire-only
    model (:func:`vascsim.scenario.lean_model`, with the scene's inlet and end sites), saved by this
    MuJoCo version (load it with the same version)."""
    import mujoco

    from vascsim.scenario import lean_model

    out.mkdir(parents=True, exist_ok=True)
    lean = lean_model(scene)
    if lean is None:
        raise SystemExit("bench_harness: the scene's wire cannot be rebuilt alone (lean_model)")
    np.savez_compressed(out / "vessel.npz", **{k: v for k, v in scene.lumen.items()})
    mujoco.mj_saveModel(lean, str(out / "wire.mjb"), None)
    (out / "info.json").write_text(json.dumps({"scene": str(scene.path), "mujoco": mujoco.__version__,
                                               "lumen_primitives": int(len(scene.lumen["lumen_p0"])),
                                               "nv": int(lean.nv)}, indent=1))
    return out


def batch_case(batch_dir: Path, device: str, wires: int, steps: int, speed: float) -> dict:
    """K copies of the wire-only model, stepped on the CPU, one query launch per step for all their
    points on ``device`` (``MonitorBatch``), query mode."""
    import mujoco

    from vascsim.harness import MonitorBatch
    from vascsim.navigation import stabilise_servos
    from vascsim.query import VesselQuery

    q = VesselQuery.from_scene(batch_dir, device=device)
    base = mujoco.MjModel.from_binary_path(str(batch_dir / "wire.mjb"))
    pairs = []
    for _ in range(wires):
        m = mujoco.MjModel.from_binary_path(str(batch_dir / "wire.mjb"))
        stabilise_servos(m)
        pairs.append((m, mujoco.MjData(m)))
    batch = MonitorBatch(pairs, q, mode="query")
    for k, mon in enumerate(batch.monitors):
        mon.data.ctrl[mon.chain.push_actuator] = speed * (1.0 + 0.1 * k / max(1, wires))   # not all in lockstep
    for _ in range(3):
        batch.step()
    # OpenBLAS's worker threads busy-wait for a while after the setup's parallel calls (the query's
    # build, the first calibration's check): let them stop, else their spinning is counted as this
    # process's CPU time and competes with the timed loop for the cores (measured: 1 wire, 816 -> ~1000
    # wire-steps per CPU second)
    time.sleep(0.5)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        batch.step()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stable = all(bool(np.all(np.isfinite(mon.data.qpos))) for mon in batch.monitors)
    return {"device": device, "wires": wires, "points": batch.n_points, "steps": steps, "nv": int(base.nv),
            "wire_steps_per_second": wires * steps / wall, "batch_steps_per_second": steps / wall,
            "cpu_wire_steps_per_second": wires * steps / cpu,
            "point_queries_per_second": batch.n_points * steps / wall, "wall_s": wall, "cpu_s": cpu,
            "query_s_per_batch_step": batch.query_seconds / max(batch.queries, 1), "stable": stable}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--wire", default="0.014", help="wire preset (80 segments; default 0.014, neurovascular)")
    ap.add_argument("--speed-m-s", type=float, default=0.02, help="push speed (default 0.02 m/s)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="warp device of the queries for the batch case")
    ap.add_argument("--wires", default="0", help="wires in the batch case (0: skip it; with --batch-dir a list: 1,8,32)")
    ap.add_argument("--cache", default=tempfile.gettempdir(), help="folder for the built BraVa scene")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--export-batch", default=None, metavar="DIR",
                    help="write the small batch folder (lumen arrays + wire-only model) for another machine, then stop")
    ap.add_argument("--batch-dir", default=None, metavar="DIR",
                    help="run only the batch case from a folder written by --export-batch (no BraVa build)")
    ap.add_argument("--batch-steps", type=int, default=None, help="steps of the batch case (default steps // 5, >= 200)")
    ap.add_argument("--timestep", type=float, default=None,
                    help="step in seconds for every case, ours and CathSim alike (default: the scene's, 1 ms)")
    ap.add_argument("--cases", default="query,native,bare,cathsim",
                    help="comma list of the cases to run (default all: query,native,bare,cathsim)")
    args = ap.parse_args(argv)
    cases = [c.strip() for c in args.cases.split(",") if c.strip()]
    known = ("query", "native", "bare", "cathsim")
    if not cases or any(c not in known for c in cases):
        print(f"bench_harness: --cases {args.cases!r}: expected a comma list of {', '.join(known)}", file=sys.stderr)
        return 2
    if args.timestep is not None and not (args.timestep > 0 and math.isfinite(args.timestep)):
        print(f"bench_harness: --timestep {args.timestep!r}: expected a positive number of seconds", file=sys.stderr)
        return 2
    if args.batch_dir:
        os.environ.setdefault("MUJOCO_GL", "egl")
        out = []
        for k in sorted({max(1, int(x)) for x in str(args.wires).split(",")}):
            out.append(batch_case(Path(args.batch_dir), args.device, k, args.batch_steps or max(200, args.steps // 5),
                                  args.speed_m_s))
            b = out[-1]
            print(f"batch ({b['device']}, {b['wires']} wires, {b['points']} points/step, {b['steps']} steps): "
                  f"{b['wire_steps_per_second']:.0f} wire-steps/s wall, {b['cpu_wire_steps_per_second']:.0f} per CPU s, "
                  f"{b['point_queries_per_second']:.3g} point queries/s, query {b['query_s_per_batch_step'] * 1e6:.0f} us "
                  f"per batch step, stable {b['stable']}", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps({"batch": out, "args": vars(args)}, indent=1))
        return 0
    if not (DATA / "brava" / "P1_whole_brain_BraVa.swc").is_file() or \
            not (DATA / "cathsim-low-tort" / "low_tort.xml").is_file():
        print(f"bench_harness: needs {DATA}/brava and {DATA}/cathsim-low-tort", file=sys.stderr)
        return 2
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from vascsim.scenario import load_scene

    scene_dir = build_brava(Path(args.cache), args.wire)
    scene = load_scene(scene_dir)
    if args.export_batch:
        print(f"[bench] batch folder: {export_batch(scene, Path(args.export_batch))}")
        return 0
    ours = mujoco.MjModel.from_xml_path(str(scene_dir / "scene.xml"))
    cath = cathsim_model(args.wire, scene_dir / "scene.xml")
    info = {"ours": {"ngeom": int(ours.ngeom), "nv": int(ours.nv), "lumen_primitives": int(len(scene.lumen["lumen_p0"]))},
            "cathsim": {"ngeom": int(cath.ngeom), "nv": int(cath.nv)}}
    if args.timestep is not None:
        from vascsim.scenario import lean_model

        if scene.lean is None:
            scene.lean = lean_model(scene) or False
        for m in (scene.model, scene.lean, ours, cath):
            if m is not False:
                m.opt.timestep = args.timestep
    if "cathsim" not in cases:
        cases.append("cathsim")          # every figure is next to the peer of the same run
    run = {"query": lambda: harness_case(scene, "query", args.steps, args.speed_m_s),
           "cathsim": lambda: plain_push(cath, args.steps, args.speed_m_s),
           "native": lambda: harness_case(scene, "native", args.steps, args.speed_m_s),
           "bare": lambda: plain_push(ours, args.steps, args.speed_m_s)}
    name = {"query": "ours query", "native": "ours native", "bare": "ours bare", "cathsim": "cathsim"}
    res = {name[c]: [] for c in known if c in cases}
    for rep in range(args.repeats):
        for c in known:
            if c in cases:
                res[name[c]].append(run[c]())
        print(f"[bench] repeat {rep + 1}/{args.repeats} done", file=sys.stderr)
    best = {k: max(v, key=lambda r: r["steps_per_second"]) for k, v in res.items()}
    wires = max(int(x) for x in str(args.wires).split(","))
    if wires > 0:
        bdir = export_batch(scene, Path(args.cache) / f"vascsim_bench_batch_{args.wire}")
        best["batch"] = batch_case(bdir, args.device, wires, args.batch_steps or max(200, args.steps // 5), args.speed_m_s)
    cs = best["cathsim"]["steps_per_second"]
    h = float(ours.opt.timestep)
    print(f"\nBraVa whole-brain scene ({info['ours']['ngeom']} geoms, {info['ours']['lumen_primitives']} lumen "
          f"round cones), wire {args.wire}\" x 80 segments (nv {info['ours']['nv']}), {args.steps} steps of "
          f"{h * 1e3:g} ms, best of {args.repeats}; CathSim low_tort: {info['cathsim']['ngeom']} geoms\n")
    print("| case | steps/s | CPU steps/s | x real time | point queries/s | vs CathSim |")
    print("|---|---|---|---|---|---|")
    for k in [k for k in ("ours query", "ours native", "ours bare", "cathsim") if k in best]:
        r = best[k]
        pq = r.get("point_queries_per_second")
        print(f"| {k} | {r['steps_per_second']:.0f} | {r['cpu_steps_per_second']:.0f} | "
              f"{r['steps_per_second'] * h:.2f} | {'' if pq is None else f'{pq:.3g}'} | "
              f"{r['steps_per_second'] / cs:.2f} |")
    for k in [k for k in ("ours query", "ours native") if k in best]:
        t = best[k]["time_per_step_us"]
        print(f"{k}: per step {t} us wall, {best[k]['cpu_time_per_step_us']} us CPU; stop {best[k]['stop_reason']} at {best[k]['progress_mm']:.1f} mm "
              f"({'moving' if best[k]['moving'] else 'NOT moving'}: {best[k]['progress_second_half_mm']:.1f} mm in the second half); "
              f"penetration max {best[k]['max_penetration_mm']:.3f} mm p95 {best[k]['p95_penetration_mm']:.4f} mm")
    if "batch" in best:
        b = best["batch"]
        print(f"batch ({b['device']}, {b['wires']} wires, {b['points']} points/step): {b['wire_steps_per_second']:.0f} "
              f"wire-steps/s, {b['point_queries_per_second']:.3g} point queries/s")
    if args.json:
        Path(args.json).write_text(json.dumps({"info": info, "best": best, "runs": res, "args": vars(args)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
