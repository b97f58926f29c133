"""Scene benchmark: our vmtk-aorta scene next to CathSim's low_tort phantom, same wire, same run.

Both scenes get the same 80-segment guidewire (``scenes.guidewire``, 0.035" preset unless
``--wire``) attached with ``MjSpec.attach``, the same simulation options (``SceneOptions``:
1 ms steps, ...) and the same wall contact parameters (solref/solimp/friction); what differs is the
vessel: ours is skeleton-derived capsule rings, CathSim's is 556 V-HACD convex hulls (meshes).

Measured, interleaved (ours, CathSim, ours, ...) so machine load hits both alike:

* compile seconds: ``MjModel.from_xml_path`` of each scene saved as XML (best of ``--repeats``);
* steps per second: the wire pushed from the inlet at 20 mm/s for ``--steps`` steps of 1 ms
  (wall clock and CPU time of ``mj_step`` only; best and median of ``--repeats``), with the mean
  contact count, the tip travel and the deepest wall contact (an untimed second run);
* ``--levers``: the same for every option override in ``LEVERS`` (solver, iterations, cone,
  integrator, islands, Jacobian, noslip, contacts off), applied to both scenes alike.

CathSim's wire goes where CathSim's own guidewire starts (origin, along +y, tip 15 mm in).

    python tools/bench_scene.py [--steps 3000] [--repeats 3] [--wire 0.035] [--levers [--lever-steps 2000]
                                [--lever-repeats 2]] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def build_ours(out_dir: Path, wire, options) -> Path:
    from recon.graph_io import read_graph
    from recon.mesh import mesh_graph
    from scenes.build import SceneParams, build_scene

    g = read_graph(DATA / "vmtk-aorta" / "aorta-centerline.vtp")
    build_scene(g, mesh_graph(g, levels=2), out_dir, formats=("mjcf",), wire=wire,
                params=SceneParams(options=options, push_steps=10))
    return out_dir / "scene.xml"


def build_cathsim(out_dir: Path, wire, options) -> Path:
    import mujoco

    from scenes.guidewire import guidewire_spec
    from scenes.mjcf import WALL_CONAFFINITY, WALL_CONTYPE, WALL_PRIORITY

    src = DATA / "cathsim-low-tort" / "low_tort.xml"
    spec = mujoco.MjSpec.from_file(str(src))
    spec.meshdir = str((src.parent / "meshes").resolve())
    options.apply(spec)
    sol = [options.contact_timeconst_s, options.contact_dampratio]
    imp = options.wall_solimp(0.5 * wire.outer_diameter_mm * 1e-3)
    for geom in spec.geoms:
        if geom.name == "visual":
            continue
        geom.contype, geom.conaffinity = WALL_CONTYPE, WALL_CONAFFINITY
        geom.solref, geom.solimp = sol, imp
        # as in our scene (scenes.mjcf): the walls' contact parameters apply as set
        geom.priority = WALL_PRIORITY
        geom.friction = [max(options.wall_friction, wire.friction), 0.005, 0.0001]
        geom.condim = 3
    # CathSim's guidewire: base at the origin, along +y, tip 15 mm past the origin
    L = wire.length_mm * 1e-3
    frame = spec.worldbody.add_frame(name="wire_mount", pos=[0.0, -(L - 0.015), 0.0],
                                     quat=[np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])
    spec.attach(guidewire_spec(wire), frame=frame, prefix="wire/")
    spec.compile()
    path = out_dir / "low_tort_with_wire.xml"
    path.write_text(spec.to_xml())
    return path


def compile_seconds(xml: Path) -> float:
    import mujoco

    t0 = time.perf_counter()
    mujoco.MjModel.from_xml_path(str(xml))
    return time.perf_counter() - t0


# Levers measured with --levers: overrides of MjModel.opt applied to both scenes alike
# (the defaults of scenes.mjcf.SceneOptions are the first row).
LEVERS = (
    ("default (SceneOptions)", {}),
    ("solver newton", {"solver": "NEWTON"}),
    ("solver cg", {"solver": "CG"}),
    ("newton, 3+3 iterations", {"solver": "NEWTON", "iterations": 3, "ls_iterations": 3}),
    ("pgs, 10 iterations", {"iterations": 10}),
    ("pgs, 50 iterations", {"iterations": 50}),
    ("cone elliptic", {"cone": "ELLIPTIC"}),
    ("integrator implicitfast", {"integrator": "IMPLICITFAST"}),
    ("integrator euler (implicit damping)", {"integrator": "EULER"}),
    ("islands off", {"disable": "ISLAND"}),
    ("jacobian dense", {"jacobian": "DENSE"}),
    ("noslip 2 iterations", {"noslip_iterations": 2}),
    ("contacts off (the wire alone)", {"disable": "CONTACT"}),
)


def apply_lever(m, lever: dict) -> None:
    """Apply a LEVERS entry to ``m.opt`` in place."""
    import mujoco

    for k, v in lever.items():
        if k == "solver":
            m.opt.solver = getattr(mujoco.mjtSolver, f"mjSOL_{v}")
        elif k == "integrator":
            m.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{v}")
        elif k == "cone":
            m.opt.cone = getattr(mujoco.mjtCone, f"mjCONE_{v}")
        elif k == "jacobian":
            m.opt.jacobian = getattr(mujoco.mjtJacobian, f"mjJAC_{v}")
        elif k == "disable":
            m.opt.disableflags |= int(getattr(mujoco.mjtDisableBit, f"mjDSBL_{v}"))
        else:
            setattr(m.opt, k, v)


def push_rate(xml: Path, steps: int, speed=0.02, lever: dict | None = None) -> dict:
    """Steps per wall-clock second and per CPU second, mean contacts, tip travel (mm) and the
    deepest wall contact (mm, MuJoCo's contact distance; negative = overlap) of a push from the
    start pose. On a shared machine the CPU-time rate is the one to compare."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(xml))
    if lever:
        apply_lever(m, lever)
    d = mujoco.MjData(m)
    d.ctrl[m.actuator("wire/wire_push").id] = speed
    tip = m.site("wire/wire_tip").id
    mujoco.mj_forward(m, d)
    p0 = d.site_xpos[tip].copy()
    ncon = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        mujoco.mj_step(m, d)
        ncon += d.ncon
    el, cpu = time.perf_counter() - t0, time.process_time() - c0
    travel = float(np.linalg.norm(d.site_xpos[tip] - p0)) * 1e3
    # physics check, untimed: the same push again, recording the deepest contact
    d2 = mujoco.MjData(m)
    d2.ctrl[m.actuator("wire/wire_push").id] = speed
    deepest, touching, niter = 0.0, 0, 0
    for _ in range(steps):
        mujoco.mj_step(m, d2)
        niter += int(d2.solver_niter[0])
        if d2.ncon:
            touching += 1
            deepest = min(deepest, float(d2.contact.dist[:d2.ncon].min()))
    return {"sps": steps / el, "cps": steps / cpu, "ncon": ncon / steps, "travel": travel,
            "deepest_mm": deepest * 1e3, "finite": bool(np.all(np.isfinite(d.qpos))),
            "contact_steps": touching / steps, "solver_iterations": niter / steps}


def levers(rows: dict, steps: int, repeats: int) -> list[dict]:
    """Steps per CPU second of both scenes under every LEVERS entry (median of ``repeats``,
    interleaved), with contacts, tip travel and the deepest contact."""
    out = []
    for name, lever in LEVERS:
        res = {k: [] for k in rows}
        for _ in range(repeats):
            for k, r in rows.items():
                res[k].append(push_rate(r["xml"], steps, lever=lever))
        row = {"lever": name, "opt": lever}
        for k, v in res.items():
            row[k] = {"steps_per_cpu_s": round(statistics.median(x["cps"] for x in v), 1),
                      "steps_per_s": round(statistics.median(x["sps"] for x in v), 1),
                      "mean_contacts": round(statistics.mean(x["ncon"] for x in v), 2),
                      "tip_travel_mm": round(statistics.mean(x["travel"] for x in v), 2),
                      "deepest_contact_mm": round(min(x["deepest_mm"] for x in v), 3),
                      "finite": all(x["finite"] for x in v)}
        row["ratio_cpu"] = round(row["ours"]["steps_per_cpu_s"] / row["cathsim"]["steps_per_cpu_s"], 3)
        out.append(row)
        o, c = row["ours"], row["cathsim"]
        print(f"{name:38s} ours {o['steps_per_cpu_s']:7.1f} /cpu-s ({o['mean_contacts']:4.2f} con, "
              f"{o['tip_travel_mm']:5.1f} mm, deepest {o['deepest_contact_mm']:6.3f} mm)   CathSim "
              f"{c['steps_per_cpu_s']:7.1f} ({c['mean_contacts']:4.2f} con, {c['tip_travel_mm']:5.1f} mm, "
              f"deepest {c['deepest_contact_mm']:6.3f} mm)   ratio {row['ratio_cpu']:.2f}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--wire", default="0.035")
    ap.add_argument("--levers", action="store_true", help="also measure every option in LEVERS on both scenes")
    ap.add_argument("--lever-steps", type=int, default=2000)
    ap.add_argument("--lever-repeats", type=int, default=2)
    ap.add_argument("--json", default=None, help="write the figures here as JSON")
    a = ap.parse_args(argv)
    if not (DATA / "cathsim-low-tort" / "low_tort.xml").is_file():
        print(f"bench_scene: {DATA} is missing the CathSim and vmtk data", file=sys.stderr)
        return 2
    import os

    import mujoco

    from scenes.guidewire import wire_preset
    from scenes.mjcf import SceneOptions

    wire = wire_preset(a.wire)
    options = SceneOptions()
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench_scene_") as tmp:
        tmp = Path(tmp)
        (tmp / "ours").mkdir()
        t0 = time.perf_counter()
        ours = build_ours(tmp / "ours", wire, options)
        build_s = time.perf_counter() - t0
        cath = build_cathsim(tmp, wire, options)
        mo, mc = mujoco.MjModel.from_xml_path(str(ours)), mujoco.MjModel.from_xml_path(str(cath))
        rows = {"ours": {"xml": ours, "ngeom": mo.ngeom, "nv": mo.nv, "compile": [], "runs": []},
                "cathsim": {"xml": cath, "ngeom": mc.ngeom, "nv": mc.nv, "compile": [], "runs": []}}
        for _ in range(a.repeats):
            for r in rows.values():
                r["compile"].append(compile_seconds(r["xml"]))
                r["runs"].append(push_rate(r["xml"], a.steps))
        lever_rows = levers(rows, a.lever_steps, a.lever_repeats) if a.levers else None
    res = {"wire": wire.name, "segments": wire.segments, "options": asdict(options), "steps": a.steps,
           "repeats": a.repeats, "our_scene_build_seconds": round(build_s, 3)}
    if a.levers:
        res["lever_steps"], res["lever_repeats"] = a.lever_steps, a.lever_repeats
    for k, r in rows.items():
        runs = r["runs"]
        res[k] = {"ngeom": int(r["ngeom"]), "nv": int(r["nv"]), "compile_s_best": round(min(r["compile"]), 4),
                  "steps_per_s_best": round(max(x["sps"] for x in runs), 1),
                  "steps_per_s_median": round(statistics.median(x["sps"] for x in runs), 1),
                  "steps_per_cpu_s_median": round(statistics.median(x["cps"] for x in runs), 1),
                  "steps_per_cpu_s_best": round(max(x["cps"] for x in runs), 1),
                  "mean_contacts": round(statistics.mean(x["ncon"] for x in runs), 2),
                  "tip_travel_mm": round(statistics.mean(x["travel"] for x in runs), 2),
                  "deepest_contact_mm": round(min(x["deepest_mm"] for x in runs), 3),
                  # steps with any contact pay the constraint solve (PGS, then the discrete
                  # integrator's update in the constrained metric); the share of such steps and the
                  # solver's iterations per step (cap: options.iterations) explain the rates
                  "steps_with_contact": round(statistics.mean(x["contact_steps"] for x in runs), 3),
                  "solver_iterations_mean": round(statistics.mean(x["solver_iterations"] for x in runs), 2)}
    o, c = res["ours"], res["cathsim"]
    res["ratio_steps_per_s"] = round(o["steps_per_s_median"] / c["steps_per_s_median"], 3)
    res["ratio_steps_per_cpu_s"] = round(o["steps_per_cpu_s_median"] / c["steps_per_cpu_s_median"], 3)
    res["load_average_start"] = [round(x, 2) for x in load0]
    res["load_average"] = [round(x, 2) for x in os.getloadavg()]
    res["cpus"] = os.cpu_count()
    res["ratio_compile_speed"] = round(c["compile_s_best"] / o["compile_s_best"], 2)
    res["real_time_at_1ms"] = bool(o["steps_per_cpu_s_median"] >= 1000.0)
    res["real_time_at_1ms_wall"] = bool(o["steps_per_s_median"] >= 1000.0)
    if lever_rows is not None:
        res["levers"] = lever_rows
    print(f"{'scene':10s} {'geoms':>7s} {'nv':>5s} {'compile s':>10s} {'steps/s med':>12s} {'steps/s best':>13s} "
          f"{'steps/cpu-s':>12s} {'contacts':>9s} {'w/contact':>10s} {'iters':>6s} {'tip mm':>7s} {'deepest mm':>11s}")
    for k in ("ours", "cathsim"):
        r = res[k]
        print(f"{k:10s} {r['ngeom']:7d} {r['nv']:5d} {r['compile_s_best']:10.4f} {r['steps_per_s_median']:12.1f} "
              f"{r['steps_per_s_best']:13.1f} {r['steps_per_cpu_s_median']:12.1f} {r['mean_contacts']:9.2f} "
              f"{r['steps_with_contact']:10.3f} {r['solver_iterations_mean']:6.2f} "
              f"{r['tip_travel_mm']:7.2f} {r['deepest_contact_mm']:11.3f}")
    print(f"ratio ours/CathSim: steps/s {res['ratio_steps_per_s']:.3f}x (per CPU second {res['ratio_steps_per_cpu_s']:.3f}x), "
          f"compile {res['ratio_compile_speed']:.1f}x faster; real time (>= 1000 steps per CPU second at 1 ms): "
          f"{res['real_time_at_1ms']} (wall clock: {res['real_time_at_1ms_wall']}); load average "
          f"{res['load_average_start']} -> {res['load_average']} on {res['cpus']} CPUs")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
