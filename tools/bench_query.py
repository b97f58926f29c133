"""Benchmark of vascsim.query (Warp) against libigl and trimesh on the same points, same run.

Scenes (built once into ``--scenes DIR`` as scene directories with ``vessel.npz``):

* ``brava``: whole-brain BraVa tree (../shared/data/brava/P1_whole_brain_BraVa.swc); surface =
  ``recon.mesh.mesh_graph(levels=2)`` triangulated, lumen round cones between its cross-sections;
* ``aorta``: vmtk aorta, surface ``aorta-surface.vtp`` (inward normals; the query flips them),
  capsules from ``aorta-centerline.vtp`` through ``recon.graph_io.read_vtp_centerlines``.

Point sets: ``near`` (random surface points, area-weighted, moved along the face normal by
a uniform offset in +-``--band-mm``; random order) and ``bbox`` (uniform in the surface's box).
For each: vascsim on both geometries, cold and warm (the points moved by ``--step-mm`` since the
previous answer, a guidewire step), next to ``igl.AABB.squared_distance`` (tree built once),
``igl.signed_distance`` (pseudonormal; builds its tree per call, as its API does) and
``trimesh.proximity.signed_distance`` (on a subsample, reported per second).

    python tools/bench_query.py --json OUT.json [--sizes 1e4 1e5 1e6] [--device cpu|cuda:0]

Writes ``{"cases": [{"name", "points", "geometry", "mode", "vascsim_qps", "igl_qps",
"igl_signed_qps", "trimesh_qps", "vs_igl", "vs_igl_signed", "vs_trimesh", ...}], "env": {...}}``
and prints a table. On CUDA it also measures the device's copy bandwidth and reports each
case's fraction of the memory-bandwidth bound (bytes each query must move: point in, results out).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"

# bytes a query must move at least: point in (12), distance/closest/normal/branch/segment/
# index/arclength/status out (4+12+12+4+4+4+4+4); warm also reads closest+status (16)
BYTES_COLD = 12 + 48
BYTES_WARM = BYTES_COLD + 16


# ----------------------------------------------------------------------------- scenes
def _read_vtp_surface(path):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(path))
    r.Update()
    tf = vtkTriangleFilter()
    tf.SetInputData(r.GetOutput())
    tf.Update()
    poly = tf.GetOutput()
    v = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    conn = vtk_to_numpy(poly.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
    return v, conn


def prepare(scenes_dir: Path, names) -> dict:
    """Scene directories with vessel.npz (built if absent); returns name -> (dir, note)."""
    from vascsim.query import VesselQuery, lumen_from_graph, lumen_from_sections, _triangulate

    out = {}
    for name in names:
        d = scenes_dir / name
        npz = d / "vessel.npz"
        note_f = d / "note.txt"
        if npz.is_file():
            out[name] = (d, note_f.read_text().strip() if note_f.is_file() else "")
            continue
        d.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if name == "brava":
            from recon.graph_io import read_graph
            from recon.mesh import mesh_graph

            g = read_graph(DATA / "brava" / "P1_whole_brain_BraVa.swc")
            surf = mesh_graph(g, levels=2)
            lumen = lumen_from_sections(surf.sections)
            v, f, fb = _triangulate(surf)
            note = ("BraVa P1 whole brain: surface recon.mesh.mesh_graph(levels=2) triangulated, "
                    "lumen = round cones between its cross-sections")
        elif name == "aorta":
            from recon.graph_io import read_vtp_centerlines

            g = read_vtp_centerlines(DATA / "vmtk-aorta" / "aorta-centerline.vtp")
            lumen = lumen_from_graph(g)
            v, f = _read_vtp_surface(DATA / "vmtk-aorta" / "aorta-surface.vtp")
            # face branch: branch of the nearest lumen primitive to the face centroid
            q = VesselQuery.from_arrays(**lumen)
            fb = q.query(v[f].mean(axis=1)).branch.astype(np.int64)
            note = ("vmtk aorta: surface aorta-surface.vtp (inward, flipped by the query), lumen from "
                    "aorta-centerline.vtp via read_vtp_centerlines")
        else:
            raise SystemExit(f"unknown dataset {name!r}")
        np.savez(npz, **lumen, surface_vertices=v, surface_faces=f, surface_face_branch=fb)
        note_f.write_text(note + "\n")
        print(f"[prepare] {name}: {len(lumen['lumen_p0'])} round cones, {len(f)} triangles "
              f"({time.perf_counter() - t0:.1f} s)", flush=True)
        out[name] = (d, note)
    return out


# ----------------------------------------------------------------------------- points
def near_points(v, f, n, band, rng):
    t = v[f]
    nrm = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    area = np.linalg.norm(nrm, axis=1)
    nrm = nrm / np.maximum(area, 1e-300)[:, None]
    k = rng.choice(len(f), size=n, p=area / area.sum())
    a, b = rng.random(n), rng.random(n)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    p = t[k, 0] + a[:, None] * (t[k, 1] - t[k, 0]) + b[:, None] * (t[k, 2] - t[k, 0])
    return p + nrm[k] * rng.uniform(-band, band, n)[:, None]


def bbox_points(v, n, rng):
    lo, hi = v.min(0), v.max(0)
    return lo + rng.random((n, 3)) * (hi - lo)


def _best_time(fn, repeat, setup=None):
    """Best of ``repeat`` runs (this machine is shared: the minimum is the least disturbed)."""
    global LAST_CPU_S
    ts, cs = [], []
    for _ in range(repeat):
        if setup is not None:
            setup()
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    LAST_CPU_S = float(cs[int(np.argmin(ts))])
    return float(np.min(ts))


LAST_CPU_S = None  # process CPU seconds of the best run of the last _best_time


def device_bandwidth(wp, device):
    """Device-to-device copy bandwidth, bytes read + written per second."""
    n = 1 << 26  # 256 MiB of float32
    a = wp.zeros(n, dtype=wp.float32, device=device)
    b = wp.zeros(n, dtype=wp.float32, device=device)
    wp.copy(b, a)
    wp.synchronize_device(device)
    ts = []
    for _ in range(10):
        t0 = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(device)
        ts.append(time.perf_counter() - t0)
    return 2 * 4 * n / float(np.median(ts))


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", required=True, help="output JSON file")
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5, 1e6])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--datasets", nargs="+", default=["brava", "aorta"])
    ap.add_argument("--kinds", nargs="+", default=["near", "bbox"])
    ap.add_argument("--geometries", nargs="+", default=["capsules", "mesh"])
    ap.add_argument("--scenes", default=str(ROOT / ".bench_scenes"), help="scene cache folder")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per case (best is kept)")
    ap.add_argument("--band-mm", type=float, default=0.25)
    ap.add_argument("--step-mm", type=float, default=0.02)
    ap.add_argument("--no-peers", action="store_true", help="skip libigl and trimesh")
    ap.add_argument("--peer-max", type=float, default=1e6, help="largest point count given to libigl")
    ap.add_argument("--trimesh-points", type=int, default=200, help="trimesh subsample (near points)")
    ap.add_argument("--trimesh-bbox-points", type=int, default=20,
                    help="trimesh subsample for bbox points (its candidate sets grow with distance)")
    ap.add_argument("--sort", action="store_true", help="also time spatially sorted (Morton) near points")
    ap.add_argument("--also-unordered", action="store_true",
                    help="also time the cold query with VesselQuery(reorder=False) (no internal Morton order)")
    ap.add_argument("--bvh", action="store_true",
                    help="also time the cold query on the BVH path alone (VesselQuery band=False)")
    ap.add_argument("--no-band", action="store_true", help="BVH path only (VesselQuery(band=False))")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    wp.init()
    from vascsim.query import VesselQuery

    scenes = prepare(Path(args.scenes), args.datasets)
    dev = wp.get_device(args.device)
    bw = device_bandwidth(wp, dev) if dev.is_cuda else None
    env = dict(device=str(dev), device_name=getattr(dev, "name", str(dev)), cpu=platform.processor(),
               cpus=os.cpu_count(), warp=wp.config.version, copy_bandwidth_Bps=bw,
               bytes_per_query_cold=BYTES_COLD, bytes_per_query_warm=BYTES_WARM)
    try:
        import igl
        import trimesh
    except ImportError:
        args.no_peers = True
    cases = []
    rng = np.random.default_rng(12345)
    for ds in args.datasets:
        d, note = scenes[ds]
        t0 = time.perf_counter()
        q = VesselQuery.from_scene(d, device=str(dev), band=not args.no_band)
        build = {}
        for g in args.geometries:
            tg = time.perf_counter()
            q.prepare(g)
            build[g] = time.perf_counter() - tg
        build_s = time.perf_counter() - t0
        env.setdefault("build", {})[ds] = dict(seconds=build, report={k: v for k, v in q.report.items()
                                                                     if k.startswith("band_") or k in (
                                                                         "capsule_primitives", "mesh_faces")})
        v, f, _ = q._surface
        if q.report.get("mesh_flipped"):
            f = f[:, [0, 2, 1]]
        print(f"[{ds}] {note}; build {build_s:.1f} s; {q.report}", flush=True)
        tree = tm = None
        if not args.no_peers:
            tree = igl.AABB()
            tree.init(v, f)
            tm = trimesh.Trimesh(v, f, process=False)
            trimesh.proximity.signed_distance(tm, v[:3] + 0.01)  # builds its r-tree
        for kind in args.kinds:
            for size in args.sizes:
                n = int(size)
                P = near_points(v, f, n, args.band_mm, rng) if kind == "near" else bbox_points(v, n, rng)
                P1 = P + rng.normal(scale=args.step_mm / np.sqrt(3), size=P.shape)
                peers = {}
                if not args.no_peers:
                    m = min(n, int(args.peer_max))
                    Pm = np.ascontiguousarray(P[:m])
                    peers["igl_qps"] = m / _best_time(lambda: tree.squared_distance(v, f, Pm), args.repeat)
                    peers["igl_signed_qps"] = m / _best_time(
                        lambda: igl.signed_distance(Pm, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL),
                        max(1, args.repeat - 1))
                    k = min(n, args.trimesh_points if kind == "near" else args.trimesh_bbox_points)
                    Pk = P[:k]
                    peers["trimesh_qps"] = k / _best_time(lambda: trimesh.proximity.signed_distance(tm, Pk), 1)
                    peers["peer_points"] = m
                    peers["trimesh_points"] = k
                variants = [("", P, P1)]
                if args.sort and kind == "near":
                    order = _morton_order(P)
                    variants.append(("-sorted", P[order], P1[order]))
                for suffix, Pa, Pb in variants:
                    pts0 = wp.array(Pa.astype(np.float32), dtype=wp.vec3, device=dev)
                    pts1 = wp.array(Pb.astype(np.float32), dtype=wp.vec3, device=dev)
                    for g in args.geometries:
                        out = q.allocate(n)
                        state = q.allocate(n)

                        def cold():
                            q.query_into(pts1, out=out, geometry=g)
                            wp.synchronize_device(dev)

                        cold()  # warm-up (module load)
                        t_cold = _best_time(cold, args.repeat)
                        cpu_cold = LAST_CPU_S
                        st = out.status.numpy()
                        q.query_into(pts0, out=state, geometry=g)  # answers at the previous step

                        def restore():
                            wp.copy(out.closest, state.closest)
                            wp.copy(out.status, state.status)
                            wp.synchronize_device(dev)

                        def warm():
                            q.query_into(pts1, out=out, geometry=g, warm=True)
                            wp.synchronize_device(dev)

                        t_warm = _best_time(warm, args.repeat, setup=restore)
                        cpu_warm = LAST_CPU_S
                        modes = [("cold", t_cold, BYTES_COLD), ("warm", t_warm, BYTES_WARM)]
                        if args.also_unordered:
                            q.reorder = False
                            cold()
                            modes.append(("cold_unordered", _best_time(cold, args.repeat), BYTES_COLD))
                            q.reorder = True
                        if args.bvh and q.band:
                            q.band = False
                            cold()
                            modes.append(("cold_bvh", _best_time(cold, args.repeat), BYTES_COLD))
                            q.band = True
                        pend = out._pend_count
                        fallback = None
                        if q.band and pend is not None:
                            q.query_into(pts1, out=out, geometry=g)
                            fallback = float(pend.numpy().sum()) / n
                        cpus = dict(cold=cpu_cold, warm=cpu_warm)
                        for mode, t, nbytes in modes:
                            c = dict(name=f"{ds}-{kind}{suffix}-{g}-{mode}-{n}", dataset=ds, kind=kind + suffix,
                                     points=n, geometry=g, mode=mode, device=str(dev), seconds=t,
                                     vascsim_qps=n / t, cpu_seconds=cpus.get(mode), loadavg=os.getloadavg()[0],
                                     exact_fraction=float(np.mean(st == 1)),
                                     bound_fraction=float(np.mean(st == 2)), band=bool(q.band and mode != "cold_bvh"),
                                     bvh_fallback_fraction=fallback if mode != "cold_bvh" else None, **peers)
                            for pk in ("igl_qps", "igl_signed_qps", "trimesh_qps"):
                                if pk in peers:
                                    c["vs_" + pk[:-4]] = c["vascsim_qps"] / peers[pk]
                            if bw:
                                c["bandwidth_bound_qps"] = bw / nbytes
                                c["bandwidth_fraction"] = c["vascsim_qps"] / c["bandwidth_bound_qps"]
                            cases.append(c)
                            print(_row(c), flush=True)
                        # written as it goes, so that a run cut short keeps what it measured
                        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
                        Path(args.json).write_text(json.dumps({"cases": cases, "env": env}, indent=1))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"cases": cases, "env": env}, indent=1))
    print()
    print(table(cases, env))
    return 0


def _morton_order(P):
    lo, hi = P.min(0), P.max(0)
    q = ((P - lo) / np.maximum(hi - lo, 1e-12) * 1023).astype(np.uint64)
    code = np.zeros(len(P), np.uint64)
    for b in range(10):
        for a in range(3):
            code |= ((q[:, a] >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b + a)
    return np.argsort(code, kind="stable")


def _fmt(x):
    if x is None:
        return "-"
    return f"{x:.3g}"


def _row(c):
    s = f"{c['name']:<44} {c['vascsim_qps']:>10.3g} q/s"
    for k in ("vs_igl", "vs_igl_signed", "vs_trimesh"):
        if k in c:
            s += f"  {k}={c[k]:.2f}"
    if "bandwidth_fraction" in c:
        s += f"  bw={100 * c['bandwidth_fraction']:.2f}%"
    return s


def table(cases, env) -> str:
    cols = ["name", "points", "vascsim_qps", "igl_qps", "igl_signed_qps", "trimesh_qps", "vs_igl",
            "vs_igl_signed", "vs_trimesh", "exact_fraction"]
    if env.get("copy_bandwidth_Bps"):
        cols += ["bandwidth_fraction"]
    lines = [f"device {env['device']} ({env.get('device_name')}), {env['cpus']} CPUs, warp {env['warp']}",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for c in cases:
        lines.append("| " + " | ".join(str(c[k]) if k in ("name", "points") else _fmt(c.get(k)) for k in cols) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
