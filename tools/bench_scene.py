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
  integrator, islands, Jacobian, noslip, contacts off), applied to both scenes alike;
* ``--tip-rolls``: the same push with the wire's mount turned about its axis so that the shaped
  tip's bend (at rest) points down (with gravity), up and to either side, in both scenes alike;
  the default mounts differ (ours bends down in the vmtk aorta, CathSim's up), and where the bend
  points decides how often the tip drags on the wall;
* ``--frictionless``: wire and walls without friction in both scenes, so that every contact is
  one constraint row (condim 1) instead of a friction pyramid's four;
* ``--tip-friction shaft``: the wire's soft tip with the shaft's friction (the presets' tips are
  hydrophilic and frictionless, ``WireParams.tip_friction``), in both scenes;
* ``--same-vessel``: one vessel walled both ways. CathSim's phantom goes through our own chain
  (``tools/cathsim_phantom.py``: its lumen as a CTA-like scan, ``recon.reconstruct``, our
  scene), and CathSim's hull scene gets its wire where our scene mounts it; both pushed as
  above, default roll and the four tip directions. The main comparison is two different
  vessels (a patient's abdominal aorta, 6-7.6 mm radius, against the phantom's 12-15 mm arch).

CathSim's wire goes where CathSim's own guidewire starts (origin, along +y, tip 15 mm in).

    python tools/bench_scene.py [--steps 3000] [--repeats 3] [--wire 0.035] [--levers [--lever-steps 2000]
                                [--lever-repeats 2]] [--tip-rolls] [--same-vessel] [--frictionless]
                                [--tip-friction preset|shaft] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

# one BLAS thread: OpenBLAS's idle threads spin after each call and their CPU time would count
# against whichever scene runs next (steps per CPU second are the figures compared)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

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
    from scenes.mjcf import WALL_CONAFFINITY, WALL_CONTYPE, WALL_PRIORITY, tip_contact, wall_condim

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
        geom.condim = wall_condim(max(options.wall_friction, wire.friction))
    # CathSim's guidewire: base at the origin, along +y, tip 15 mm past the origin
    L = wire.length_mm * 1e-3
    frame = spec.worldbody.add_frame(name="wire_mount", pos=[0.0, -(L - 0.015), 0.0],
                                     quat=[np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])
    # the same wire as in our scene, tip contact parameters included
    spec.attach(guidewire_spec(wire, tip_contact=tip_contact(options, wire)), frame=frame, prefix="wire/")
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


TIP_DIRECTIONS = ("down", "up", "side+", "side-")


def tip_bend(xml: Path) -> tuple:
    """The wire's shaft axis and the unit direction its shaped tip bends to at rest (world frame),
    and gravity's unit vector: ``(axis, bend, g)``."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(xml))
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos_spring
    mujoco.mj_forward(m, d)
    segs = [i for i in range(m.nbody) if (m.body(i).name or "").startswith("wire/wire_seg")]
    P = d.xpos[segs]
    n = len(P)
    axis = P[n // 2] - P[n // 2 - n // 8]
    axis /= np.linalg.norm(axis)
    lat = d.site_xpos[m.site("wire/wire_tip").id] - P[3 * n // 4]
    lat -= (lat @ axis) * axis
    g = np.asarray(m.opt.gravity, float)
    return axis, lat / np.linalg.norm(lat), g / max(np.linalg.norm(g), 1e-300)


def tip_target(axis, g, direction: str) -> np.ndarray:
    """The unit direction across the wire's ``axis`` that ``direction`` (``TIP_DIRECTIONS``) names:
    gravity ``g`` projected across the axis, its opposite, or either side of both."""
    down = g - (g @ axis) * axis
    down /= np.linalg.norm(down)
    side = np.cross(axis, down)
    return {"down": down, "up": -down, "side+": side, "side-": -side}[direction]


def rolled(xml: Path, direction: str) -> Path:
    """``xml`` with its ``wire_mount`` frame turned about the wire's axis so that the tip bends
    ``direction`` (``TIP_DIRECTIONS``: with gravity, against it, or across it either way)."""
    import re

    axis, bend, g = tip_bend(xml)
    want = tip_target(axis, g, direction)
    th = math.atan2(float(np.cross(bend, want) @ axis), float(bend @ want))
    txt = xml.read_text()
    mt = re.search(r'(<frame name="wire_mount"[^>]*?quat=")([^"]+)(")', txt)
    if mt is None:
        raise SystemExit(f"bench_scene: {xml} has no wire_mount frame with a quat")
    q = np.array([float(v) for v in mt.group(2).split()])
    # the mount's z axis is the wire's axis: a turn about local z by th
    c, s_ = math.cos(th / 2), math.sin(th / 2)
    w1, x1, y1, z1 = q
    q2 = [w1 * c - z1 * s_, x1 * c + y1 * s_, y1 * c - x1 * s_, z1 * c + w1 * s_]
    path = xml.parent / f"{xml.stem}_tip_{direction}.xml"      # (beside it: relative asset paths)
    path.write_text(txt[:mt.start(2)] + " ".join(f"{v:.12g}" for v in q2) + txt[mt.end(2):])
    return path


def _summary(runs: dict) -> dict:
    """Per scene, the median CPU rate and the mean contact figures of its ``push_rate`` runs, and
    the ratio ours / CathSim."""
    row = {}
    for k, v in runs.items():
        row[k] = {"steps_per_cpu_s": round(statistics.median(x["cps"] for x in v), 1),
                  "mean_contacts": round(statistics.mean(x["ncon"] for x in v), 2),
                  "steps_with_contact": round(statistics.mean(x["contact_steps"] for x in v), 3),
                  "tip_travel_mm": round(statistics.mean(x["travel"] for x in v), 2),
                  "deepest_contact_mm": round(min(x["deepest_mm"] for x in v), 3)}
    row["ratio_cpu"] = round(row["ours"]["steps_per_cpu_s"] / row["cathsim"]["steps_per_cpu_s"], 3)
    return row


def tip_rolls(rows: dict, steps: int, repeats: int, label: str = "") -> dict:
    """Steps per CPU second of both scenes with the tip bent each way of ``TIP_DIRECTIONS``
    (median of ``repeats``, interleaved), and over all four (total steps / total CPU seconds)."""
    res = {"directions": {}}
    tot = {k: [0, 0.0] for k in rows}
    for direction in TIP_DIRECTIONS:
        xs = {k: rolled(r["xml"], direction) for k, r in rows.items()}
        for k, x in xs.items():       # the turn did what it says
            axis, bend, g = tip_bend(x)
            want = tip_target(axis, g, direction)
            if not bend @ want > 0.999:
                raise SystemExit(f"bench_scene: turning {k}'s mount left its tip bent {bend @ want:.3f} along {direction}")
        runs = {k: [] for k in rows}
        for _ in range(repeats):
            for k, x in xs.items():
                runs[k].append(push_rate(x, steps))
        row = _summary(runs)
        for k, v in runs.items():
            tot[k][0] += steps * len(v)
            tot[k][1] += sum(steps / x["cps"] for x in v)
        res["directions"][direction] = row
        o, c = row["ours"], row["cathsim"]
        print(f"{label}tip bent {direction:6s} ours {o['steps_per_cpu_s']:7.1f} /cpu-s ({o['mean_contacts']:4.2f} con, "
              f"{o['steps_with_contact']:.3f} with)   CathSim {c['steps_per_cpu_s']:7.1f} ({c['mean_contacts']:4.2f} con, "
              f"{c['steps_with_contact']:.3f} with)   ratio {row['ratio_cpu']:.3f}", flush=True)
    res["all"] = {k: round(n / cpu, 1) for k, (n, cpu) in tot.items()}
    res["ratio_all"] = round(res["all"]["ours"] / res["all"]["cathsim"], 3)
    print(f"{label}all four: ours {res['all']['ours']:.1f}, CathSim {res['all']['cathsim']:.1f} steps per CPU second, "
          f"ratio {res['ratio_all']:.3f}", flush=True)
    return res


def same_vessel(tmp: Path, wire, options, steps: int, repeats: int) -> dict:
    """Our scene of CathSim's phantom (reconstructed) against CathSim's hulls, the wire mounted
    alike (our scene's ``wire_mount``); default roll and ``TIP_DIRECTIONS``."""
    import re

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from cathsim_phantom import build_phantom_scene

    t0 = time.perf_counter()
    ours = build_phantom_scene(tmp / "phantom", wire, options)
    build_s = time.perf_counter() - t0
    cath = build_cathsim(tmp / "phantom", wire, options)
    mount = re.search(r'<frame name="wire_mount"[^>]*>', ours.read_text()).group(0)
    txt = cath.read_text()
    cath2 = cath.parent / "low_tort_our_mount.xml"
    cath2.write_text(txt.replace(re.search(r'<frame name="wire_mount"[^>]*>', txt).group(0), mount))
    rep = json.loads((ours.parent / "scene_report.json").read_text())
    out = {"reconstruct_and_build_seconds": round(build_s, 1), "graph": rep["graph"],
           "walls": {k: rep["walls"].get(k) for k in ("count", "gap_max_mm", "gap_below_instrument", "patch_spheres")},
           "inlet": rep["inlet"]}
    rows = {"ours": {"xml": ours}, "cathsim": {"xml": cath2}}
    runs = {k: [] for k in rows}
    for _ in range(repeats):
        for k, r in rows.items():
            runs[k].append(push_rate(r["xml"], steps))
    default = _summary(runs)
    out["default_roll"] = default
    o, c = default["ours"], default["cathsim"]
    print(f"same vessel (CathSim's phantom, reconstructed: {rep['graph']['branches']} branches, "
          f"{rep['walls']['count']} wall capsules, gap {rep['walls']['gap_max_mm']:.3f} mm): ours "
          f"{o['steps_per_cpu_s']:.1f} /cpu-s ({o['mean_contacts']:.2f} con), CathSim's hulls {c['steps_per_cpu_s']:.1f} "
          f"({c['mean_contacts']:.2f} con), ratio {default['ratio_cpu']:.3f}", flush=True)
    out["tip_rolls"] = tip_rolls(rows, steps, repeats, label="same vessel, ")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--wire", default="0.035")
    ap.add_argument("--levers", action="store_true", help="also measure every option in LEVERS on both scenes")
    ap.add_argument("--lever-steps", type=int, default=2000)
    ap.add_argument("--lever-repeats", type=int, default=2)
    ap.add_argument("--tip-rolls", action="store_true",
                    help="also measure both scenes with the tip bent down, up and to either side")
    ap.add_argument("--same-vessel", action="store_true",
                    help="also compare on one vessel: our scene of CathSim's phantom (reconstructed) and its hulls")
    ap.add_argument("--frictionless", action="store_true",
                    help="wire and walls without friction (one-row contacts, condim 1) in both scenes")
    ap.add_argument("--tip-friction", choices=("preset", "shaft"), default="preset",
                    help="the wire's soft tip: the preset's (hydrophilic, frictionless: one-row contacts) or "
                         "with the shaft's friction (the wire before tip_friction existed)")
    ap.add_argument("--json", default=None, help="write the figures here as JSON")
    a = ap.parse_args(argv)
    if not (DATA / "cathsim-low-tort" / "low_tort.xml").is_file():
        print(f"bench_scene: {DATA} is missing the CathSim and vmtk data", file=sys.stderr)
        return 2
    import mujoco

    from scenes.guidewire import wire_preset
    from scenes.mjcf import SceneOptions

    wire = wire_preset(a.wire, friction=0.0) if a.frictionless else wire_preset(a.wire)
    if a.tip_friction == "shaft":
        wire = wire_preset(wire, tip_friction=None)
    options = SceneOptions(wall_friction=0.0) if a.frictionless else SceneOptions()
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
        for r in rows.values():       # where each scene's own mount bends the tip: 1 down, -1 up
            axis, bend, g = tip_bend(r["xml"])
            r["tip_bend_down"] = round(float(bend @ tip_target(axis, g, "down")), 3)
        lever_rows = levers(rows, a.lever_steps, a.lever_repeats) if a.levers else None
        roll_rows = tip_rolls(rows, a.steps, a.repeats) if a.tip_rolls else None
        same = same_vessel(tmp, wire, options, a.steps, a.repeats) if a.same_vessel else None
    res = {"wire": wire.name, "segments": wire.segments, "wire_friction": wire.friction,
           "wire_tip_friction": wire.tip_friction_value,
           "options": asdict(options), "steps": a.steps,
           "repeats": a.repeats, "our_scene_build_seconds": round(build_s, 3)}
    if a.levers:
        res["lever_steps"], res["lever_repeats"] = a.lever_steps, a.lever_repeats
    for k, r in rows.items():
        runs = r["runs"]
        res[k] = {"ngeom": int(r["ngeom"]), "nv": int(r["nv"]), "compile_s_best": round(min(r["compile"]), 4),
                  "tip_bend_down": r["tip_bend_down"],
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
    if roll_rows is not None:
        res["tip_rolls"] = roll_rows
    if same is not None:
        res["same_vessel"] = same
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
