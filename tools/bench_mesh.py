#!/usr/bin/env python
"""Benchmark: skeleton to smooth surface, vascsim vs PyGEL3D's skeleton_to_feq, same run.

Measures seconds (median of --repeat runs) and peak memory (growth of the process's peak
RSS during one run, after imports and reading the graph; each case in a fresh process) to L0 and to L2 for the
whole-brain BraVa tree, mesh sizes, and the ICA surface against vascularmd's
``surface_mesh_closed.vtk`` (distances, face counts).

    python tools/bench_mesh.py [--repeat 3] [--json OUT]

Population mode (issue 19): every ``*.swc`` / ``*.vtp`` / ``*.json`` skeleton in DIR (and any
--extra files) through ``recon.mesh.mesh_graph(levels=2)``; one row per tree with the outcome,
the guarantees (watertight, manifold, outward, genus = cycles), the distances to the true lumen
(``recon.lumen``: union of round cones between each sample and its parent) both ways, in total
and per part (tubes, joints, ends), kappa1 RMS on tube walls of L1, and seconds; the worst tree
named with what the skeleton has where its error is largest, and pictures of its worst joint and
worst tube.

    python tools/bench_mesh.py --population ../shared/data/brava-trees [--extra F ...]
        [--samples 60000] [--json docs/results/mesh/population.json] [--pictures docs/mesh_population]
    python tools/bench_mesh.py --population ../shared/data/brava-trees --large 2 [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"

CASE = textwrap.dedent(r"""
    import json, resource, sys, time
    import numpy as np
    which, path, levels, repeat = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    from recon.graph_io import read_graph
    g = read_graph(path)
    def rss():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if which == "vascsim":
        from recon.mesh import mesh_graph
        import recon.polymesh, recon.subdivision, scipy.spatial, scipy.sparse.linalg  # imports outside timing
        def once():
            s = mesh_graph(g, levels=levels, check=False)
            m = s.final
            return m.n_vertices, m.n_faces, int((m.counts - 2).sum())
    else:
        from pygel3d import graph as pg, hmesh
        def once():
            G = pg.Graph()
            ids, radii = {}, []
            for n, p in g.nodes.items():
                ids[("n", n)] = G.add_node(p)
            for b in g.branches.values():
                prev = ids[("n", b.source)]
                for i, p in enumerate(b.points[1:-1], 1):
                    k = G.add_node(p)
                    G.connect_nodes(prev, k)
                    prev = k
                G.connect_nodes(prev, ids[("n", b.target)])
            # radii per node: nearest branch sample
            pos = G.positions()
            allp = np.concatenate([b.points for b in g.branches.values()])
            allr = np.concatenate([b.radii for b in g.branches.values()])
            from scipy.spatial import cKDTree
            _, idx = cKDTree(allp).query(pos)
            m = hmesh.skeleton_to_feq(G, allr[idx])
            for _ in range(levels):
                hmesh.cc_subdivide(m)
            nf = m.no_allocated_faces()
            tri = sum(len(m.circulate_face(f)) - 2 for f in m.faces())
            return m.no_allocated_vertices(), nf, tri
    base = rss()
    once()  # warm-up (first-call costs); the peak memory of one run is taken here
    peak = rss() - base
    times, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        sizes = once()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    print(json.dumps({"seconds": float(np.median(times)), "cpu_seconds": float(np.median(cpu)), "peak_mb": peak,
                      "peak_total_mb": rss(), "vertices": sizes[0], "faces": sizes[1], "triangles": sizes[2]}))
""")


def run_case(which, path, levels, repeat):
    out = subprocess.run([sys.executable, "-c", CASE, which, str(path), str(levels), str(repeat)],
                         capture_output=True, text=True, cwd=ROOT)
    if out.returncode != 0:
        return {"error": out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare_vascularmd(levels=2):
    """ICA: our surface vs vascularmd's closed quad surface (mm)."""
    import numpy as np
    import trimesh
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter
    from vtkmodules.vtkIOLegacy import vtkPolyDataReader

    from recon.graph_io import read_graph
    from recon.mesh import mesh_graph

    r = vtkPolyDataReader()
    r.SetFileName(str(DATA / "brava" / "surface_mesh_closed.vtk"))
    r.Update()
    poly = r.GetOutput()
    n_cells = poly.GetNumberOfCells()
    tf = vtkTriangleFilter()
    tf.SetInputData(poly)
    tf.Update()
    tp = tf.GetOutput()
    V = vtk_to_numpy(tp.GetPoints().GetData()).astype(float)
    F = vtk_to_numpy(tp.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    peer = trimesh.Trimesh(V, F, process=False)
    s = mesh_graph(read_graph(DATA / "brava" / "example_centerline_ICA.swc"), levels=levels)
    T, _ = s.final.triangulate()
    ours = trimesh.Trimesh(s.final.vertices, T, process=False)

    def one_way(a, b, n=40000):
        import igl
        p, _ = trimesh.sample.sample_surface_even(a, n, seed=0)
        d2, _, _ = igl.point_mesh_squared_distance(p, b.vertices, b.faces.astype(np.int64))
        d = np.sqrt(d2)
        return {"max": float(d.max()), "mean": float(d.mean()), "rms": float(np.sqrt((d ** 2).mean()))}

    return {"ours_faces": int(s.final.n_faces), "ours_triangles": int(len(T)),
            "vascularmd_cells": int(n_cells), "vascularmd_triangles": int(len(F)),
            "ours_to_vascularmd_mm": one_way(ours, peer), "vascularmd_to_ours_mm": one_way(peer, ours),
            "ours_watertight": bool(ours.is_watertight), "vascularmd_watertight": bool(peer.is_watertight)}

# --------------------------------------------------------------------------- population (issue 19)
def _lumen_of(path):
    from recon.graph_io import read_graph
    from recon.lumen import lumen_from_graph, lumen_from_swc

    return lumen_from_swc(path) if path.suffix.lower() == ".swc" else lumen_from_graph(read_graph(path))


def _skeleton_near(path, q, radius_mm=3.0):
    """What the SWC skeleton has near ``q`` (mm): the largest radius jump between a sample and
    its parent, the sharpest kink, the shortest segment relative to its radius, coincident
    samples, and the nearest sample of another branch (not within 6 samples along the tree)."""
    import numpy as np
    from scipy.spatial import cKDTree

    from recon.graph_io import read_swc_samples

    if path.suffix.lower() != ".swc":
        return {}
    s = read_swc_samples(path)
    xyz, rad, par = s["xyz"], s["radius"], s["parent"]
    tree = cKDTree(xyz)
    i_near = int(tree.query(q)[1])
    radius_mm = max(radius_mm, 3.0 * float(rad[i_near]))
    near = np.array(tree.query_ball_point(q, radius_mm), dtype=np.int64)
    near = near[par[near] >= 0]
    out = {"samples_within_mm": radius_mm, "samples": int(len(near))}
    if not len(near):
        return out
    p = par[near]
    seg = np.linalg.norm(xyz[near] - xyz[p], axis=1)
    ratio = np.maximum(rad[near], rad[p]) / np.minimum(rad[near], rad[p])
    k = int(np.argmax(ratio))
    out["radius_jump"] = {"ratio": float(ratio[k]), "from_mm": float(rad[p[k]]), "to_mm": float(rad[near[k]]),
                          "over_mm": float(seg[k]), "sample_id": int(s["id"][near[k]])}
    out["coincident_samples"] = int((seg <= 1e-9).sum())
    out["shortest_segment_over_radius"] = float((seg / np.maximum(rad[near], rad[p])).min())
    gp = par[p]
    ok = (gp >= 0) & (seg > 1e-9)
    if ok.any():
        a = xyz[near[ok]] - xyz[p[ok]]
        b = xyz[p[ok]] - xyz[gp[ok]]
        nb = np.linalg.norm(b, axis=1)
        good = nb > 1e-9
        if good.any():
            cosang = np.einsum("ij,ij->i", a[good], b[good]) / (np.linalg.norm(a[good], axis=1) * nb[good])
            j = int(np.argmin(cosang))
            out["sharpest_kink_deg"] = float(np.degrees(np.arccos(np.clip(cosang[j], -1, 1))))
            out["sharpest_kink_sample_id"] = int(s["id"][near[ok][good][j]])
    # nearest sample of another branch: not within 6 parent links of the nearest sample
    i0 = int(near[np.argmin(np.linalg.norm(xyz[near] - q, axis=1))])
    kin = set()
    frontier = {i0}
    children = {}
    for c, pp in enumerate(par):
        if pp >= 0:
            children.setdefault(int(pp), []).append(c)
    for _ in range(6):
        nxt = set()
        for i in frontier:
            kin.add(i)
            if par[i] >= 0:
                nxt.add(int(par[i]))
            nxt.update(children.get(i, []))
        frontier = nxt - kin
    kin |= frontier
    others = [i for i in tree.query_ball_point(xyz[i0], 3.0 * radius_mm) if i not in kin]
    if others:
        d = np.linalg.norm(xyz[others] - xyz[i0], axis=1) - rad[others] - rad[i0]
        j = int(np.argmin(d))
        out["nearest_other_branch_gap_mm"] = float(d[j])
    out["local_radius_mm"] = float(rad[i0])
    return out


def _why(diag, part):
    """A one-line cause from the skeleton's features near the worst point."""
    if not diag:
        return f"largest error at a {part} point"
    causes = []
    if diag.get("radius_jump", {}).get("ratio", 1) >= 1.5:
        j = diag["radius_jump"]
        causes.append(f"radius jump {j['from_mm']:.2f} -> {j['to_mm']:.2f} mm over {j['over_mm']:.2f} mm "
                      f"(x{j['ratio']:.1f}, sample {j['sample_id']})")
    if diag.get("sharpest_kink_deg", 0) >= 60:
        causes.append(f"kink of {diag['sharpest_kink_deg']:.0f} deg (sample {diag['sharpest_kink_sample_id']})")
    if diag.get("nearest_other_branch_gap_mm", 9) < 0.1:
        causes.append(f"another branch {diag['nearest_other_branch_gap_mm']:.2f} mm away (lumens touch)")
    if diag.get("coincident_samples", 0):
        causes.append(f"{diag['coincident_samples']} coincident sample(s)")
    if diag.get("shortest_segment_over_radius", 9) < 0.3:
        causes.append(f"a segment {diag['shortest_segment_over_radius']:.2f} radii long")
    here = f" [our surface there: {diag['surface_here']}]" if "surface_here" in diag else ""
    return f"{part}: " + ("; ".join(causes) if causes else
                          f"no skeleton defect within {diag.get('samples_within_mm'):.1f} mm") + here


def _crop_picture(mesh, lumen, centre, half_mm, path, title, lumen_points=None, lumen_dist=None):
    """The final surface's triangles near ``centre`` (grey, lit) and the true lumen's boundary
    samples there, coloured by their distance to the surface (what the surface leaves out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    T, _ = mesh.triangulate()
    V = mesh.vertices
    near = np.all(np.abs(V - centre) <= half_mm, axis=1)
    tri = V[T[near[T].all(axis=1)]]
    fig = plt.figure(figsize=(13, 6.5), dpi=100)
    for k, (elev, azim) in enumerate(((20, -60), (70, 30))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if len(tri):
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
            e, a = np.radians(elev), np.radians(azim)
            light = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            shade = 0.3 + 0.7 * np.abs(n @ light)
            ax.add_collection3d(Poly3DCollection(tri, facecolors=np.clip(shade[:, None] * [0.8, 0.8, 0.82], 0, 1),
                                                 edgecolor="none", alpha=0.55))
        sc = None
        if lumen_points is not None:
            m = np.all(np.abs(lumen_points - centre) <= half_mm, axis=1)
            sc = ax.scatter(*lumen_points[m].T, c=lumen_dist[m], cmap="inferno_r", s=2, vmin=0,
                            vmax=max(0.5, float(lumen_dist[m].max()) if m.any() else 0.5))
        ax.scatter(*centre, c="cyan", s=40, marker="x")
        for j, lab in enumerate("xyz"):
            getattr(ax, f"set_{lab}lim")(centre[j] - half_mm, centre[j] + half_mm)
            getattr(ax, f"set_{lab}label")(f"{lab} mm")
        ax.view_init(elev, azim)
        if sc is not None and k == 1:
            fig.colorbar(sc, ax=ax, shrink=0.6, label="true-lumen sample to surface, mm")
    fig.suptitle(title)
    fig.savefig(path)
    plt.close(fig)


def measure_tree(path, *, samples=60_000, keep=False):
    """One row of the population table (and, with ``keep``, the surface, lumen and samples)."""
    import time

    import numpy as np

    from recon.errors import VascsimError
    from recon.graph_io import read_graph
    from recon.lumen import lumen_accuracy, tube_kappa1_rms
    from recon.mesh import mesh_graph, mesh_report_level

    row = {"tree": path.name}
    t0 = time.perf_counter()
    try:
        g = read_graph(path)
        t1 = time.perf_counter()
        surf = mesh_graph(g, levels=2, check=False)
        row["seconds_to_L2"] = time.perf_counter() - t1
    except VascsimError as e:
        row.update(outcome="refused", error=str(e).splitlines()[0], seconds=time.perf_counter() - t0)
        return (row, None) if keep else row
    fin = mesh_report_level(surf.final)
    cyc = sorted(surf.report["graph"] and [len(b) - len(n) + 1 for n, b in surf.graph.components() if b])
    got = sorted(fin["genus"]) if isinstance(fin["genus"], list) else [fin["genus"]]
    row.update(outcome="meshed", branches=len(surf.graph.branches), joints=len(surf.graph.joints()),
               faces_L2=int(fin["faces"]), watertight=bool(fin["watertight"]), manifold=bool(fin["manifold"]),
               oriented=bool(fin["oriented"]), outward=bool(fin["outward"]),
               genus_total=int(sum(got)), cycles_total=int(sum(cyc)), genus_is_cycles=got == cyc)
    row["guarantees"] = bool(row["watertight"] and row["manifold"] and row["oriented"] and row["outward"]
                             and row["genus_is_cycles"])
    lumen = _lumen_of(path)
    acc = lumen_accuracy(surf.final, lumen, n_samples=samples, keep_samples=keep)
    smp = acc.pop("samples", None)
    row.update(acc)
    row["kappa1_rms_tubes_L1"] = tube_kappa1_rms(surf.levels[1], lumen)
    row["seconds"] = time.perf_counter() - t0
    row["score_p99"] = max(acc["to_lumen"]["all"]["p99"], acc["from_lumen"]["all"]["p99"])
    return (row, (surf, lumen, smp)) if keep else row


def _fmt(v, w=6, p=2):
    return f"{'-':>{w}s}" if v is None else f"{v:{w}.{p}f}"


def population_table(rows) -> str:
    """The markdown table of a population run."""
    head = ("| tree | outcome | branches | guarantees (wt/mf/out/genus) | to lumen RMS / P99 / max | "
            "tubes | joints | ends | from lumen RMS / P99 / max | tubes | joints | ends | kappa1 L1 tubes | s to L2 | s |")
    lines = [head, "|" + "---|" * head.count("|")[:-1] if False else "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        if r["outcome"] != "meshed":
            lines.append(f"| {r['tree']} | {r['outcome']}: {r.get('error', '')} |" + " |" * 13)
            continue
        g = "/".join("y" if r[k] else "**n**" for k in ("watertight", "manifold", "outward", "genus_is_cycles"))

        def trio(d):
            return f"{d['rms']:.3f} / {d['p99']:.3f} / {d['max']:.2f}" if d["n"] else "-"

        def two(d):
            return f"{d['rms']:.3f} / {d['p99']:.3f}" if d["n"] else "-"
        t, f = r["to_lumen"], r["from_lumen"]
        lines.append(f"| {r['tree']} | meshed | {r['branches']} | {g} | {trio(t['all'])} | {two(t['tubes'])} | "
                     f"{two(t['joints'])} | {two(t['ends'])} | {trio(f['all'])} | {two(f['tubes'])} | "
                     f"{two(f['joints'])} | {two(f['ends'])} | {_fmt(r['kappa1_rms_tubes_L1'], 5, 3)} | "
                     f"{r['seconds_to_L2']:.2f} | {r['seconds']:.1f} |")
    return "\n".join(lines)


def run_population(folder, extra, *, samples=60_000, json_out=None, pictures=None):
    import gc

    import numpy as np

    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".swc", ".vtp", ".json")) \
        + [p for p in extra if p.is_file()]
    if not files:
        sys.exit(f"bench_mesh: no skeleton (.swc, .vtp, .json) in {folder}")
    rows = []
    for p in files:
        r = measure_tree(p, samples=samples)
        rows.append(r)
        if r["outcome"] == "meshed":
            print(f"{p.name:28s} {'ok' if r['guarantees'] else 'GUARANTEE FAILED'} to {r['to_lumen']['all']['rms']:.3f}/"
                  f"{r['to_lumen']['all']['p99']:.3f}/{r['to_lumen']['all']['max']:.2f} from "
                  f"{r['from_lumen']['all']['rms']:.3f}/{r['from_lumen']['all']['p99']:.3f}/"
                  f"{r['from_lumen']['all']['max']:.2f} k1 {_fmt(r['kappa1_rms_tubes_L1'], 5, 3)} "
                  f"{r['seconds_to_L2']:.2f}s", flush=True)
        else:
            print(f"{p.name:28s} {r['outcome']}: {r.get('error')}", flush=True)
        gc.collect()
    meshed = [r for r in rows if r["outcome"] == "meshed"]
    summary = {"trees": len(rows), "meshed": len(meshed),
               "guarantees_held": sum(r["guarantees"] for r in meshed)}
    worst = None
    if meshed:
        worst = max(meshed, key=lambda r: (not r["guarantees"], r["score_p99"]))
        for key in ("to_lumen", "from_lumen"):
            for stat in ("rms", "p99", "max"):
                summary[f"{key}_{stat}_worst"] = max(r[key]["all"][stat] for r in meshed)
        summary["worst_tree"] = worst["tree"]
        # what the skeleton has where the worst tree is worst
        path = next(p for p in files if p.name == worst["tree"])
        row, (surf, lumen, smp) = measure_tree(path, samples=samples, keep=True)
        diag = {}
        for part_name, code in (("joint", 1), ("tube", 0), ("end", 2)):
            best = None
            for side in ("surface", "lumen"):
                m = smp[f"{side}_part"] == code
                if m.any():
                    i = np.nonzero(m)[0][np.argmax(smp[f"{side}_distance"][m])]
                    cand = (float(smp[f"{side}_distance"][i]), smp[side][i], side)
                    best = cand if best is None or cand[0] > best[0] else best
            if best is None:
                continue
            near = _skeleton_near(path, best[1])
            # what our surface has there: the nearest final vertex's faces (a tube of a branch, or
            # the patch of a joint)
            import scipy.spatial

            vi = int(scipy.spatial.cKDTree(surf.final.vertices).query(best[1])[1])
            face = np.repeat(np.arange(surf.final.n_faces), surf.final.counts)[surf.final.indices == vi][0]
            fb, fn = int(surf.final.face_branch[face]), int(surf.final.face_node[face])
            near["surface_here"] = (f"joint patch of node {fn} (degree {surf.graph.degree(fn)})" if fn >= 0
                                    else f"tube of branch {fb}")
            near["surface_vertex_distance_mm"] = float(np.linalg.norm(surf.final.vertices[vi] - best[1]))
            diag[part_name] = {"distance_mm": best[0], "point_mm": [float(x) for x in best[1]],
                               "measured_from": best[2], "skeleton": near, "why": _why(near, part_name)}
            if pictures and part_name in ("joint", "tube"):
                Path(pictures).mkdir(parents=True, exist_ok=True)
                half = max(2.0, 4.0 * near.get("local_radius_mm", 1.0), 1.5 * best[0])
                png = Path(pictures) / f"worst_{part_name}_{path.stem}.png"
                _crop_picture(surf.final, lumen, np.asarray(best[1]), half, png,
                              f"{path.name}: worst {part_name} point (x), {best[0]:.2f} mm from the "
                              f"{'true lumen' if best[2] == 'surface' else 'surface'}; grey: our L2 surface",
                              lumen_points=smp["lumen"], lumen_dist=smp["lumen_distance"])
                diag[part_name]["picture"] = str(png.relative_to(ROOT)) if png.resolve().is_relative_to(ROOT) else str(png)
        summary["worst"] = diag
        summary["why"] = "; ".join(d["why"] + f" ({d['distance_mm']:.2f} mm)" for d in diag.values())
    table = population_table(rows)
    print(table)
    print(json.dumps(summary, indent=1))
    if json_out:
        Path(json_out).write_text(json.dumps({"summary": summary, "rows": rows}, indent=1))


def run_large(folder, *, copies=1, json_out=None):
    """Every skeleton of ``folder`` side by side (200 mm apart) as one graph, ``copies`` times:
    seconds per mesh stage against the graph's size (issue 19's large graphs)."""
    import time

    import numpy as np

    from recon.graph import VascularGraph
    from recon.graph_io import read_graph
    from recon.mesh import mesh_graph

    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".swc")
    rows = []
    for k in range(1, copies + 1):
        big = VascularGraph()
        t = 0
        for _ in range(k):
            for f in files:
                g = read_graph(f)
                off = np.array([200.0 * (t % 10), 200.0 * (t // 10), 0.0])
                t += 1
                ids = {n: big.add_node(p + off) for n, p in g.nodes.items()}
                for b in g.branches.values():
                    big.add_branch(ids[b.source], ids[b.target], b.points + off, b.radii)
        big.validate()
        t0 = time.perf_counter()
        s = mesh_graph(big, levels=2, check=False)
        row = {"trees": t, "branches": len(big.branches), "joints": len(big.joints()),
               "faces_L2": int(s.final.n_faces), "seconds": time.perf_counter() - t0, "stages": s.report["seconds"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
        del s
    if json_out:
        Path(json_out).write_text(json.dumps({"large": rows}, indent=1))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", help="write the figures as JSON here")
    ap.add_argument("--population", metavar="DIR", help="mesh every skeleton in DIR and measure it (issue 19)")
    ap.add_argument("--extra", nargs="*", default=None, help="more skeleton files for --population "
                    "(default: brava P1, the ICA tree and the vmtk aorta centerline)")
    ap.add_argument("--samples", type=int, default=60_000, help="area-uniform samples per surface (>= 40000)")
    ap.add_argument("--pictures", help="folder for the worst tree's worst joint / tube pictures (PNG)")
    ap.add_argument("--large", type=int, metavar="K", help="with --population: every tree of DIR side by side "
                    "as one graph, 1..K copies, seconds per stage (large-graph scaling)")
    args = ap.parse_args(argv)
    if args.population and args.large:
        run_large(Path(args.population), copies=args.large, json_out=args.json)
        return
    if args.population:
        extra = args.extra if args.extra is not None else [
            DATA / "brava" / "P1_whole_brain_BraVa.swc", DATA / "brava" / "example_centerline_ICA.swc",
            DATA / "vmtk-aorta" / "aorta-centerline.vtp"]
        run_population(Path(args.population), [Path(e) for e in extra], samples=args.samples,
                       json_out=args.json, pictures=args.pictures)
        return
    brava = DATA / "brava" / "P1_whole_brain_BraVa.swc"
    if not brava.is_file():
        sys.exit(f"bench_mesh: {brava} is missing")
    rows = []
    for levels in (0, 2):
        ours = run_case("vascsim", brava, levels, args.repeat)
        peer = run_case("pygel3d", brava, levels, args.repeat)
        rows.append({"case": f"BraVa whole brain to L{levels}", "vascsim": ours, "pygel3d_feq": peer})
    print(f"{'case':32s} {'tool':12s} {'seconds':>8s} {'cpu s':>8s} {'peak MB':>8s} {'verts':>8s} {'faces':>8s} {'tris':>8s}")
    for r in rows:
        for tool in ("vascsim", "pygel3d_feq"):
            m = r[tool]
            if "error" in m:
                print(f"{r['case']:32s} {tool:12s} error: {m['error']}")
                continue
            print(f"{r['case']:32s} {tool:12s} {m['seconds']:8.3f} {m['cpu_seconds']:8.3f} {m['peak_mb']:8.1f} {m['vertices']:8d} "
                  f"{m['faces']:8d} {m['triangles']:8d}")
        if "error" not in r["vascsim"] and "error" not in r["pygel3d_feq"]:
            ratio = r["pygel3d_feq"]["seconds"] / r["vascsim"]["seconds"]
            r["speed_ratio_peer_over_ours"] = ratio
            print(f"{'':32s} ratio pygel3d/vascsim time: {ratio:.2f}x")
    cmp = compare_vascularmd()
    print("ICA vs vascularmd surface_mesh_closed.vtk:", json.dumps(cmp))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "ica_vs_vascularmd": cmp}, indent=1))


if __name__ == "__main__":
    main()
