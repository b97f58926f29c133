#!/usr/bin/env python
"""Benchmark: cohort throughput of ``vascsim batch`` (cases per minute) for 1 and 2 Dask workers.

A cohort of seeded variants (radius scaling, a stenosis, angle jitter) of the demo network
and of a Y junction goes through mesh + scene (+ harness when that stage is importable).
Measured in the same run:

* ``serial``: the same cases through :func:`vascsim.batch.run_case` in one process, no Dask
  (the peer: what Dask costs, and what it buys);
* ``dask N``: a LocalCluster of N single-threaded worker processes (N in ``--workers``).

For each engine the table gives the wall seconds of the cases (workers started and warmed
up beforehand: imports done by a first case that is not timed), cases per minute, the
speed-up over 1 worker and the scaling efficiency ``T1 / (N T_N)``; the cluster start-up
and warm-up seconds are listed separately. This machine is shared: the load average at
start and end is printed with the table.

    python tools/bench_batch.py [--variants 6] [--workers 1,2] [--levels 2] [--push-steps 300] [--harness-steps 200]
                                [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _manifest(d: Path, variants: int, levels: int, push_steps: int, harness_steps: int, harness: bool) -> Path:
    from recon.examples import demo_graph, y_junction
    from recon.graph_io import write_graph

    write_graph(demo_graph(), d / "demo.json")
    write_graph(y_junction(), d / "y.json")
    common = (f"levels = {levels}\nformats = \"mjcf\"\npush_steps = {push_steps}\n"
              f"harness_steps = {harness_steps}\n" + ("" if harness else 'stages = "mesh,scene"\n'))
    text = f"[defaults]\n{common}\n"
    for name, inp in (("demo", "demo.json"), ("y", "y.json")):
        text += (f'[[case]]\ncase = "{name}"\ninput = "{inp}"\nvariants = {variants}\nseed = 11\n'
                 'radius_scale = [0.85, 1.15]\nstenosis = [0.2, 0.5]\nangle_jitter_deg = 4\n\n')
    text += '[[case]]\ncase = "warm"\ninput = "y.json"\nvariants = 1\nseed = 99\nradius_scale = [1.0, 1.0]\n'
    (d / "cohort.toml").write_text(text)
    return d / "cohort.toml"


def _serial(cases, warm, out: Path) -> tuple[float, float]:
    from vascsim.batch import run_case

    run_case(warm, out / "warm-serial", force=True)
    t0 = time.perf_counter()
    cpu = 0.0
    for c in cases:
        r = run_case(c, out, force=True)
        if r["status"] == "error":
            raise SystemExit(f"case {c.name} failed: {r['error']}")
        cpu += r["cpu_seconds"]
    return time.perf_counter() - t0, cpu


def _dask(cases, warm, out: Path, n: int, memory_limit: str) -> tuple[float, float, float]:
    from distributed import Client

    from vascsim.batch import local_cluster, parse_memory, run_batch, run_case

    t0 = time.perf_counter()
    with local_cluster(n, parse_memory(memory_limit)) as cluster:  # the cluster run_batch would start
        with Client(cluster) as client:
            # warm every worker: one untimed case each (imports of mesh/scene/mujoco)
            futs = [client.submit(run_case, warm, str(out / f"warm-{i}"), force=True, pure=False,
                                  workers=[w], allow_other_workers=False)
                    for i, w in enumerate(client.scheduler_info()["workers"])]
            client.gather(futs)
            startup = time.perf_counter() - t0
            doc = run_batch(cases, out, scheduler=cluster.scheduler_address, memory_limit=None, force=True,
                            progress=False)
    bad = [r for r in doc["cases"] if r["status"] == "error"]
    if bad:
        raise SystemExit(f"{len(bad)} case(s) failed, e.g. {bad[0]['case']}: {bad[0]['error']}")
    return doc["seconds"], startup, sum(r["cpu_seconds"] for r in doc["cases"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", type=int, default=6, help="variants per anatomy (2 anatomies; default 6)")
    ap.add_argument("--workers", default="1,2", help="comma list of LocalCluster sizes (default 1,2)")
    ap.add_argument("--levels", type=int, default=2, help="Catmull-Clark levels (default 2)")
    ap.add_argument("--push-steps", type=int, default=300, help="steps of the scene's push check (default 300)")
    ap.add_argument("--harness-steps", type=int, default=200, help="steps of the harness check (default 200)")
    ap.add_argument("--no-harness", action="store_true", help="mesh and scene only")
    ap.add_argument("--memory-limit", default="3GB", help="per worker (default 3GB)")
    ap.add_argument("--no-serial", action="store_true", help="skip the serial (no Dask) peer")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.workers.split(",") if s.strip()]

    from vascsim.batch import read_manifest

    tmp = Path(tempfile.mkdtemp(prefix="bench_batch."))
    try:
        specs = read_manifest(_manifest(tmp, args.variants, args.levels, args.push_steps, args.harness_steps,
                                        not args.no_harness))
        warm = next(c for c in specs if c.name.startswith("warm"))
        cases = [c for c in specs if not c.name.startswith("warm")]
        load0 = os.getloadavg()
        rows = []
        if not args.no_serial:
            t, cpu = _serial(cases, warm, tmp / "serial")
            rows.append({"engine": "serial (no Dask)", "workers": 1, "seconds": t, "startup_s": 0.0, "cpu_s": cpu})
        for n in sizes:
            t, st, cpu = _dask(cases, warm, tmp / f"dask{n}", n, args.memory_limit)
            rows.append({"engine": "Dask LocalCluster", "workers": n, "seconds": t, "startup_s": st, "cpu_s": cpu})
        load1 = os.getloadavg()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    t1 = next((r["seconds"] for r in rows if r["engine"].startswith("Dask") and r["workers"] == 1), None)
    for r in rows:
        r["cases"] = len(cases)
        r["cases_per_min"] = 60.0 * len(cases) / r["seconds"]
        if t1 and r["engine"].startswith("Dask"):
            r["speedup_vs_1"] = t1 / r["seconds"]
            r["efficiency"] = t1 / (r["workers"] * r["seconds"])
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    stages = ",".join(s for s in ("mesh", "scene", "harness") if not (s == "harness" and args.no_harness))
    print(f"vascsim batch throughput: {len(cases)} cases (variants of demo network + Y junction), levels="
          f"{args.levels}, stages mesh+scene(mjcf, push {args.push_steps} steps)"
          f"{f'+harness ({args.harness_steps} steps)' if 'harness' in stages else ''}; {cpus} CPUs; load average "
          f"{load0[0]:.1f} -> {load1[0]:.1f}")
    print(f"{'engine':<20}{'workers':>8}{'cases':>7}{'seconds':>9}{'cases/min':>11}{'speed-up':>10}"
          f"{'efficiency':>12}{'CPU s/case':>12}{'start+warm s':>14}")
    for r in rows:
        sp = f"{r['speedup_vs_1']:.2f}" if "speedup_vs_1" in r else "-"
        ef = f"{100 * r['efficiency']:.0f} %" if "efficiency" in r else "-"
        print(f"{r['engine']:<20}{r['workers']:>8}{r['cases']:>7}{r['seconds']:>9.1f}{r['cases_per_min']:>11.1f}"
              f"{sp:>10}{ef:>12}{r['cpu_s'] / r['cases']:>12.2f}{r['startup_s']:>14.1f}")
    print("CPU s/case: CPU time of the process running each case, summed over cases / cases; wall time above it "
          "on a loaded machine is time spent waiting for a core.")
    ser = next((r for r in rows if r["engine"].startswith("serial")), None)
    if ser and t1:
        print(f"Dask 1 worker / serial time ratio: {t1 / ser['seconds']:.2f} (the cost of the engine per case)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "cpus": cpus, "load_average": [load0, load1],
                                               "levels": args.levels, "push_steps": args.push_steps}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
