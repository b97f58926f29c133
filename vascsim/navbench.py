"""Navigation benchmark over a population of anatomies: does the wire get where it is sent?

:func:`population` lists the anatomies (BraVa whole-brain trees, the vmtk aorta, the CathSim
phantom's reconstructed vessel, the demo network with its loop), :func:`build_anatomy_scene`
builds (and caches) each one's scene with its wire, :func:`navigation_targets` picks the ends a
wire can reach, :func:`run_target` drives the wire to one of them and measures the run, and
:func:`run_benchmark` does all of it over worker processes. ``tools/bench_navigation.py`` is the
command line.

Definitions (also in ``docs/navigation.md``):

* **reachable end**: a vessel end connected to the inlet whose route (the shortest path along
  the centrelines, :func:`vascsim.navigation.plan_path`) has every lumen radius at least the wire
  radius + ``clearance_mm`` (0.3 mm) and is no longer than the wire's length less 10 mm (the wire
  cannot be pushed past its own length; the harness's wire is 160 mm for the 0.014", 300 mm for the
  0.035");
* **reached**: the tip within ``max(2 mm, r)`` of the target (r: the target vessel's radius);
* **escaped**: a wire point outside the wall by more than the wire radius;
* **path ratio**: the tip's path length over the route length (1 = straight in);
* **tip force**: per step, the norm of the sum of the wall forces on the shaped tip's points
  (query mode: the monitor's response; native: MuJoCo's contact forces); max over the run, mean
  over the steps in which the tip touches; **wall force**: per step the sum of the force norms
  over all vessel-wall contacts, max and mean over the steps with any contact;
* **real-time factor**: simulated seconds over wall seconds of the stepping loop, and over CPU
  seconds (the figure that survives a shared machine).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.errors import InputError

__all__ = ["Anatomy", "population", "build_anatomy_scene", "navigation_targets", "run_target", "run_benchmark",
           "summarise"]

# the benchmark's first ten trees (those with ends within the 160 mm 0.014" wire's reach first, so
# that --quick's three have targets), then the other ten of ../shared/data/brava-trees
DEFAULT_BRAVA = ("BH0003", "BG09", "BH0005", "BG05", "BG08", "BH0002", "BH0004", "BH0006", "BG0002", "BG06",
                 "BG10", "BG11", "BG13", "BG15", "BG0020", "BH0008", "BH0009", "BH0011", "BH0014", "BH0015")


@dataclass(frozen=True)
class Anatomy:
    """One anatomy of the benchmark: ``kind`` is ``graph`` (a skeleton file), ``demo`` (the built-in
    network) or ``cathsim`` (CathSim's phantom through ``tools/cathsim_phantom.py``)."""

    name: str
    kind: str
    source: str
    wire: str
    loops: bool = False


def population(data_dir, *, brava: int = 10) -> list[Anatomy]:
    """The benchmark's anatomies found under ``data_dir`` (``../shared/data``): ``brava`` BraVa
    trees (0.014" wire), the vmtk aorta (0.035"), CathSim's phantom (0.035") and the demo network
    (a circle of Willis: 0.014", one loop)."""
    d = Path(data_dir)
    out = []
    trees = d / "brava-trees"
    for name in DEFAULT_BRAVA[:brava]:
        f = trees / f"{name}.swc"
        if f.is_file():
            out.append(Anatomy(f"brava-{name}", "graph", str(f), "0.014"))
    f = d / "vmtk-aorta" / "aorta-centerline.vtp"
    if f.is_file():
        out.append(Anatomy("vmtk-aorta", "graph", str(f), "0.035"))
    f = d / "cathsim-low-tort" / "meshes" / "low_tort" / "visual.stl"
    if f.is_file():
        out.append(Anatomy("cathsim-phantom", "cathsim", str(f), "0.035"))
    out.append(Anatomy("demo-network", "demo", "recon.examples.demo_graph", "0.014", loops=True))
    return out


def build_anatomy_scene(anat: Anatomy, root) -> Path:
    """The scene folder of ``anat`` under ``root`` (built once: a folder with ``scene.xml`` and
    ``vessel.npz`` is reused). MJCF only, with the anatomy's wire preset."""
    from recon.graph_io import read_graph
    from scenes.build import SceneParams, build_scene

    out = Path(root) / anat.name
    if (out / "scene.xml").is_file() and (out / "vessel.npz").is_file() and (out / "graph.json").is_file():
        return out
    tmp = Path(root) / f".{anat.name}.tmp"
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    if anat.kind == "graph":
        g = read_graph(anat.source)
    elif anat.kind == "demo":
        from recon.examples import demo_graph

        g = demo_graph()
    elif anat.kind == "cathsim":
        import importlib.util

        tool = Path(__file__).resolve().parents[1] / "tools" / "cathsim_phantom.py"
        spec = importlib.util.spec_from_file_location("_cathsim_phantom", tool)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        gj = Path(root) / f"{anat.name}.graph.json"
        if not gj.is_file():
            work = Path(root) / f".{anat.name}.recon"
            work.mkdir(parents=True, exist_ok=True)
            (work / "graph.json").unlink(missing_ok=True)
            mod.reconstruct_phantom(work)
            (work / "graph.json").replace(gj)
        g = read_graph(gj)
    else:
        raise InputError(f"anatomy {anat.name}: kind {anat.kind!r}, expected graph, demo or cathsim")
    build_scene(g, None, tmp, formats=("mjcf",), wire=anat.wire, params=SceneParams(push_steps=10))
    if out.exists():
        import shutil

        shutil.rmtree(out)
    tmp.replace(out)
    return out


def navigation_targets(scene, *, wire_radius_mm: float, wire_length_mm: float, clearance_mm: float = 0.3,
                       sample: int | None = None, seed: int = 0) -> list[dict]:
    """The reachable ends of a loaded scene (see the module docs), each with its route's length,
    narrowest radius, sharpest turn at a joint and joint count; all of them, or a seeded sample of
    ``sample`` spread over route length (sorted by length, one drawn from each of ``sample`` equal
    bins)."""
    from .navigation import branch_polylines, plan_path, route_turns

    polys = branch_polylines(scene.lumen)
    cache = {}
    rows = []
    for n in scene.graph.ends():
        if n == scene.inlet_node:
            continue
        try:
            p = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=int(n), polylines=polys,
                          cache=cache)
        except InputError:
            continue
        if p.radius.min() < wire_radius_mm + clearance_mm or p.length_mm > wire_length_mm - 10.0:
            continue
        turns = route_turns(p)
        rows.append({"node": int(n), "route_mm": round(p.length_mm, 2), "min_radius_mm": round(float(p.radius.min()), 3),
                     "target_radius_mm": round(float(p.radius[-1]), 3),
                     "max_turn_deg": round(max((a for _, _, a, _ in turns), default=0.0), 1),
                     "joints": len(turns)})
    rows.sort(key=lambda r: (r["route_mm"], r["node"]))
    if sample is not None and len(rows) > sample:
        rng = np.random.default_rng(seed)
        edges = np.linspace(0, len(rows), sample + 1).round().astype(int)
        rows = [rows[int(rng.integers(a, b))] for a, b in zip(edges[:-1], edges[1:]) if b > a]
    return rows


def run_target(scene, target: dict, *, mode: str = "query", steps: int = 12000, tip: str | None = "auto",
               seed: int = 0, frame_png=None) -> dict:
    """Drive the scene's wire to ``target`` (a row of :func:`navigation_targets`) and measure the run
    (see the module docs). ``frame_png``: where to draw the last frame when the run fails."""
    from .scenario import _render_matplotlib, run_scenario, tip_and_wall_forces

    t0 = time.perf_counter()
    res = run_scenario(scene, target=int(target["node"]), mode=mode, steps=steps, seed=seed, tip=tip, frame_every=50)
    s = res.summary
    a = res.arrays
    path = res.path
    tipF, wallF = tip_and_wall_forces(a, s["wire"]["points"], 2 * s["wire"]["tip_segments"] + 1, mode)
    tip_final = np.asarray(s["tip_final_mm"], float)
    r_t = float(path.radius_at(path.length_mm))
    gap = float(np.linalg.norm(tip_final - path.target))
    reached = bool(s["reached_target"] or gap <= max(2.0, r_t))
    dt = float(s["timestep_s"])
    touching = tipF > 0
    walled = wallF > 0
    row = dict(target)
    row.update({
        "reached": reached, "escaped": bool(s["escaped"]), "stop_reason": s["stop_reason"],
        "steps": int(s["steps"]), "simulated_s": float(s["simulated_seconds"]),
        "time_to_target_s": float(s["simulated_seconds"]) if reached else None,
        "progress_mm": float(s["progress_mm"]), "route_driven_mm": float(s["path_length_mm"]),
        "gap_to_target_mm": round(gap, 3),
        "path_ratio": round(float(s["tip_travel_mm"]) / max(float(s["path_length_mm"]), 1e-9), 3),
        "tip_force_max_n": round(float(tipF.max()) if len(tipF) else 0.0, 4),
        "tip_force_mean_n": round(float(tipF[touching].mean()) if touching.any() else 0.0, 4),
        "wall_force_max_n": round(float(wallF.max()) if len(wallF) else 0.0, 4),
        "wall_force_mean_n": round(float(wallF[walled].mean()) if walled.any() else 0.0, 4),
        "max_penetration_mm": float(s["max_penetration_mm"]),
        "wall_s": float(s["wall_seconds"]), "cpu_s": float(s["cpu_seconds"]),
        "real_time_factor": float(s["real_time_factor"]),
        "cpu_real_time_factor": round(float(s["simulated_seconds"]) / max(float(s["cpu_seconds"]), 1e-9), 4),
        "retries": int(s["retries"]), "route_switches": int(s["route_switches"]),
        "tip_shape": s.get("tip_shape"), "mode": mode, "seed": int(seed),
        "recoveries": s["recoveries"][-6:],
        "run_s": round(time.perf_counter() - t0, 2),
    })
    row["moving"] = bool(reached or row["progress_mm"] >= 0.5 * row["route_driven_mm"])
    if not reached:
        row["cause"] = failure_cause(row)
        if frame_png is not None:
            try:   # VTK offscreen (EGL works in a worker process, MuJoCo's context may not)
                from ._pictures import render_frame_png

                render_frame_png(res, frame_png, title=f"end {row.get('node', '')}: "
                                                       f"{row['cause'][:90]}")
                row["frame_png"] = str(frame_png)
            except Exception:  # noqa: BLE001 (no offscreen GL: the plain drawing)
                try:
                    from PIL import Image

                    img = _render_matplotlib(res, np.array([len(res.frames_qpos) - 1]), (640, 480))
                    Image.fromarray(img).save(frame_png)
                    row["frame_png"] = str(frame_png)
                except Exception as e:  # noqa: BLE001 (a picture is a bonus)
                    row["frame_png"] = f"not drawn: {type(e).__name__}"
    return row


def failure_cause(row: dict) -> str:
    """One line: why a run did not reach its target (stop reason, where, the last recoveries)."""
    ev = row.get("recoveries") or []
    whys = sorted({e["why"] for e in ev})
    where = f"at {row['progress_mm']:.1f} of {row['route_driven_mm']:.1f} mm"
    if row["stop_reason"] == "escaped":
        return f"escaped {where}"
    if row["stop_reason"] == "unstable":
        return f"unstable {where}"
    last = f"; last recoveries: {', '.join(whys)} near {ev[-1]['s_mm']:.1f} mm (branch {ev[-1]['branch']})" if ev else ""
    return f"{row['stop_reason']} {where}, {row['retries']} retries, {row['route_switches']} route switches{last}"


_SCENES = {}


def _job(args):
    scene_dir, target, mode, steps, tip, seed, png = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from .scenario import load_scene

    if scene_dir not in _SCENES:
        _SCENES.clear()
        _SCENES[scene_dir] = load_scene(scene_dir)
    try:
        row = run_target(_SCENES[scene_dir], target, mode=mode, steps=steps, tip=tip, seed=seed, frame_png=png)
    except Exception as e:  # noqa: BLE001 (one failed run is a row, not the end of the benchmark)
        row = dict(target)
        row.update(reached=False, escaped=False, stop_reason="error", cause=f"error: {type(e).__name__}: {e}",
                   mode=mode, seed=seed, moving=False)
    row["anatomy"] = Path(scene_dir).name
    return row


def run_benchmark(anatomies, scene_root, *, mode: str = "query", steps: int = 12000, sample: int | None = 10,
                  seed: int = 0, tip: str | None = "auto", workers: int = 1, frames_dir=None,
                  log=print) -> dict:
    """Build the scenes, pick the targets and run every one (in ``workers`` processes). Returns
    ``{"runs": [...], "anatomies": [...], "summary": summarise(runs)}``."""
    t0 = time.perf_counter()
    from .scenario import load_scene

    jobs, anat_rows = [], []
    for anat in anatomies:
        tb = time.perf_counter()
        d = build_anatomy_scene(anat, scene_root)
        sc = load_scene(d)
        w = sc.report.get("wire") or {}
        r_w, L_w = 0.5 * float(w.get("outer_diameter_mm", 0.0)), float(w.get("length_mm", 0.0))
        tg = navigation_targets(sc, wire_radius_mm=r_w, wire_length_mm=L_w,
                                sample=sample if anat.kind == "graph" and anat.name.startswith("brava") else None,
                                seed=seed)
        anat_rows.append({"anatomy": anat.name, "wire": anat.wire, "targets": len(tg), "loops": anat.loops,
                          "scene_s": round(time.perf_counter() - tb, 1), "inlet_node": sc.inlet_node})
        log(f"{anat.name}: {len(tg)} targets ({time.perf_counter() - tb:.0f} s)")
        for t in tg:
            png = None
            if frames_dir is not None:
                Path(frames_dir).mkdir(parents=True, exist_ok=True)
                png = str(Path(frames_dir) / f"{anat.name}_end{t['node']}.png")
            jobs.append((str(d), t, mode, steps, tip, seed, png))
    runs = []
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            for row in pool.imap_unordered(_job, jobs):
                runs.append(row)
                log(_line(row))
    else:
        for j in jobs:
            row = _job(j)
            runs.append(row)
            log(_line(row))
    runs.sort(key=lambda r: (r["anatomy"], r.get("route_mm", 0), r["node"]))
    return {"runs": runs, "anatomies": anat_rows, "summary": summarise(runs),
            "settings": {"mode": mode, "steps": steps, "sample": sample, "seed": seed, "tip": tip, "workers": workers},
            "seconds": round(time.perf_counter() - t0, 1)}


def _line(r) -> str:
    ok = "reached" if r.get("reached") else "FAILED "
    extra = "" if r.get("reached") else f"  [{r.get('cause', '')}]"
    return (f"{r['anatomy']:<18} end {r['node']:>5} {r.get('route_mm', 0):7.1f} mm  {ok} "
            f"ratio {r.get('path_ratio', float('nan')):.2f} tipF {r.get('tip_force_max_n', float('nan')):.3f} N "
            f"rtf {r.get('real_time_factor', float('nan')):.2f} ({r.get('cpu_real_time_factor', float('nan')):.2f} cpu)"
            f"{extra}")


def summarise(runs: list[dict]) -> dict:
    """Success rate, escapes, penetration and force extremes, path ratio and real-time factors (the
    speed over moving wires only), overall and per anatomy."""
    def block(rs):
        if not rs:
            return {}
        ok = [r for r in rs if r.get("reached")]
        mv = [r for r in rs if r.get("moving") and "real_time_factor" in r]
        num = lambda k, sel=rs: [float(r[k]) for r in sel if r.get(k) is not None]  # noqa: E731
        out = {"runs": len(rs), "reached": len(ok), "success": round(len(ok) / len(rs), 4),
               "escapes": sum(1 for r in rs if r.get("escaped")),
               "max_penetration_mm": max(num("max_penetration_mm"), default=None),
               "tip_force_max_n": max(num("tip_force_max_n"), default=None),
               "tip_force_mean_n": round(float(np.mean(num("tip_force_mean_n"))), 4) if num("tip_force_mean_n") else None,
               "path_ratio_median": round(float(np.median(num("path_ratio", ok))), 3) if ok else None,
               "time_to_target_median_s": round(float(np.median(num("time_to_target_s", ok))), 3) if ok else None}
        if mv:
            rt, ct = np.array(num("real_time_factor", mv)), np.array(num("cpu_real_time_factor", mv))
            out.update(moving_runs=len(mv), rtf_min=round(float(rt.min()), 3), rtf_median=round(float(np.median(rt)), 3),
                       rtf_max=round(float(rt.max()), 3), cpu_rtf_min=round(float(ct.min()), 3),
                       cpu_rtf_median=round(float(np.median(ct)), 3), runs_at_or_above_real_time_cpu=int((ct >= 1).sum()))
        return out

    by = {}
    for r in runs:
        by.setdefault(r["anatomy"], []).append(r)
    return {"all": block(runs), "per_anatomy": {k: block(v) for k, v in sorted(by.items())},
            "failures": [{"anatomy": r["anatomy"], "node": r["node"], "route_mm": r.get("route_mm"),
                          "cause": r.get("cause", "")} for r in runs if not r.get("reached")]}


def write_json(result: dict, path) -> None:
    from recon._files import atomic_write_text
    from recon._json import dumps

    atomic_write_text(path, dumps(result))


def _finite(x) -> bool:
    return x is not None and math.isfinite(float(x))
