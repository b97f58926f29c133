"""Navigation benchmark: success over a population of anatomies, with CathSim's scene as the speed peer.

Anatomies (``vascsim.navbench.population``): BraVa whole-brain trees of ``../shared/data/brava-trees``
(0.014" wire), the vmtk aorta and CathSim's phantom reconstructed by our chain (0.035"), the demo
network with its loop (0.035"). Targets: every reachable end (the route's radius at least the wire
radius + 0.3 mm everywhere, the route shorter than the wire less 10 mm), a seeded sample of
``--sample`` per BraVa tree. Each run: ``vascsim.scenario.run_scenario`` in ``--mode`` with the tip
shape chosen for the route (``--tip auto``) or given. Definitions: ``vascsim/navbench.py`` and
``docs/navigation.md``.

The peer: CathSim's ``low_tort`` scene with the same wire (``tools/bench_scene.py``'s build),
pushed in plain MuJoCo in the same run, steps per wall and CPU second, so the real-time factors of
ours can be read against it on this machine's load.

    python tools/bench_navigation.py [--quick] [--workers N] [--brava 10] [--sample 10] [--steps 12000]
                                     [--mode query|native] [--tip auto|angled45|...] [--scenes DIR]
                                     [--frames DIR] [--json out.json] [--anatomy NAME ...]

``--quick``: 3 BraVa trees with 3 targets each, the aorta, the demo network (about 10 minutes on
one core).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def cathsim_peer(tmp: Path, wire_name: str, steps: int) -> dict | None:
    """CathSim's scene with our wire pushed at 20 mm/s: steps per wall and CPU second."""
    import importlib.util

    if not (DATA / "cathsim-low-tort" / "low_tort.xml").is_file():
        return None
    spec = importlib.util.spec_from_file_location("_bench_scene", ROOT / "tools" / "bench_scene.py")
    bs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bs)
    from scenes.guidewire import wire_preset
    from scenes.mjcf import SceneOptions

    xml = bs.build_cathsim(tmp, wire_preset(wire_name), SceneOptions())
    r = bs.push_rate(xml, steps)
    return {"wire": wire_name, "steps": steps, "steps_per_s": round(r["sps"], 1), "cpu_steps_per_s": round(r["cps"], 1),
            "real_time_factor": round(r["sps"] * 1e-3, 3), "cpu_real_time_factor": round(r["cps"] * 1e-3, 3),
            "mean_contacts": round(r["ncon"], 2)}


def table(result: dict) -> str:
    rows = ["| anatomy | runs | reached | escapes | max pen. mm | tip F max / mean N | path ratio (median) | "
            "time to target (median) s | rtf wall (min/median) | rtf CPU (min/median) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    per = dict(result["summary"]["per_anatomy"])
    per["**all**"] = result["summary"]["all"]
    for k, b in per.items():
        if not b:
            continue
        f = lambda x, d=3: "-" if x is None else f"{x:.{d}f}"  # noqa: E731
        rows.append(f"| {k} | {b['runs']} | {b['reached']} ({100 * b['success']:.0f} %) | {b['escapes']} | "
                    f"{f(b['max_penetration_mm'])} | {f(b['tip_force_max_n'])} / {f(b['tip_force_mean_n'])} | "
                    f"{f(b['path_ratio_median'], 2)} | {f(b['time_to_target_median_s'], 2)} | "
                    f"{f(b.get('rtf_min'), 2)} / {f(b.get('rtf_median'), 2)} | "
                    f"{f(b.get('cpu_rtf_min'), 2)} / {f(b.get('cpu_rtf_median'), 2)} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 BraVa trees x 3 targets, the aorta and the demo network")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--brava", type=int, default=10, help="BraVa trees (default 10)")
    ap.add_argument("--sample", type=int, default=10, help="targets per BraVa tree (default 10; 0 = every reachable end)")
    ap.add_argument("--steps", type=int, default=12000, help="step budget per run (default 12000 = 12 s)")
    ap.add_argument("--mode", choices=("query", "native"), default="query")
    ap.add_argument("--tip", default="auto", help="tip shape: auto (per route), angled45, angled60, angled90, J, scene")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", default=str(ROOT / ".bench_scenes" / "navigation"), help="scene cache folder")
    ap.add_argument("--frames", default=None, help="folder for the last frame of each failed run")
    ap.add_argument("--anatomy", nargs="*", default=None, help="only these anatomies (names as listed)")
    ap.add_argument("--peer-steps", type=int, default=2000)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)

    import tempfile

    from vascsim.navbench import population, run_benchmark, write_json

    pop = population(DATA, brava=3 if a.quick else a.brava)
    if a.quick:
        pop = [p for p in pop if p.kind != "cathsim"]
    if a.anatomy:
        pop = [p for p in pop if p.name in set(a.anatomy)]
    sample = 3 if a.quick else (a.sample or None)
    tip = None if a.tip == "scene" else a.tip
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        peer = {w: cathsim_peer(Path(tmp), w, a.peer_steps) for w in sorted({p.wire for p in pop})}
    for w, p in peer.items():
        if p:
            print(f"peer: CathSim low_tort with our {w} wire: {p['steps_per_s']:.0f} steps/s wall "
                  f"({p['real_time_factor']:.2f}x real time), {p['cpu_steps_per_s']:.0f} per CPU s")
    res = run_benchmark(pop, a.scenes, mode=a.mode, steps=a.steps, sample=sample, seed=a.seed, tip=tip,
                        workers=a.workers, frames_dir=a.frames)
    with tempfile.TemporaryDirectory() as tmp:   # the peer again after the runs (load drifts)
        peer_after = {w: cathsim_peer(Path(tmp), w, a.peer_steps) for w in sorted({p.wire for p in pop})}
    res["peer"] = {"before": peer, "after": peer_after}
    res["quick"] = bool(a.quick)
    print()
    print(table(res))
    s = res["summary"]["all"]
    print(f"\nreached {s['reached']}/{s['runs']} ({100 * s['success']:.1f} %), escapes {s['escapes']}, "
          f"max penetration {s['max_penetration_mm']} mm, tip force max {s['tip_force_max_n']} N "
          f"mean {s['tip_force_mean_n']} N; {time.perf_counter() - t0:.0f} s")
    for f in res["summary"]["failures"]:
        print(f"  failed: {f['anatomy']} end {f['node']} ({f['route_mm']} mm): {f['cause']}")
    if a.json:
        write_json(res, a.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
