"""Reconstruction on real anatomy: expert label maps scanned with their own header, real scans.

    python tools/bench_real.py ../shared/data/real --out bench_real_out [--cases topcow,vmr] [--json FILE]
    python tools/bench_real.py path/to/cow_labels_mr_007.nii.gz --modality mra
    python tools/bench_real.py --trees ../shared/data/brava-trees [--all | --sample 3 --seed 0] \
        [--trees ../shared/data/brava/P1_whole_brain_BraVa.swc] --out docs/real_data

A folder is searched for the cases it knows (``DIR`` or ``DIR/real``):

* ``topcow/cow_labels_*.nii.gz``: TopCoW circle-of-Willis labels, scanned as TOF-MRA;
* ``parse/*_label.nii.gz``: PARSE pulmonary-artery labels, scanned as CTA on lung
  (reconstructed without the mesh stage: the surface scored is S0);
* ``vmr-*/``: a Vascular Model Repository case (``image.mha`` in cm, ``segmentation.mha``,
  ``centerlines.vtp``), reconstructed from the real image with ``units=cm`` and a seed on
  the largest VMTK vessel, scored against the segmentation and the centerlines;
* ``topcow/mra_crop.mha``: a real TOF-MRA without a label (cycles, components, picture).

A **population of traced trees** (``--trees``: a folder of SWC files, mm, or one file;
repeatable) is the whole-brain head-CTA case: each tree is voxelised on a 0.45 x 0.45 x
0.6 mm grid (``recon.tree_scan.voxelise_tree``: the round-cone union, i.e. the true lumen,
as truth mask and partial-volume occupancy), scanned as a head CTA (+350 HU blood on +40 HU
brain, PSF half a voxel, noise SD 20 HU), reconstructed without the mesh stage and scored
(``recon.tree_scan.score_tree``): one row per tree, the worst tree named with its cause. A
folder gives a seeded sample of ``--sample`` trees (default 3, to fit a shared 2-core
machine) unless ``--all``; files given directly always run.

A label map given directly is scanned with ``--modality``. Each case prints one row (the
table of docs/real_data.md) and writes ``OUT/<case>.png`` (lit, VTK offscreen) and
``OUT/<case>.json``. The peer measured in the same run is a plain threshold of the same
scan halfway between tissue and vessel: its Betti numbers beside ours.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _cases(target: Path, modality: str | None):
    """(name, kind, paths) of every case under ``target``."""
    if target.is_file():
        kind = "label"
        return [(target.name.split(".")[0], kind, {"label": target, "modality": modality or "mra"})]
    base = target / "real" if (target / "real").is_dir() else target
    out = []
    for f in sorted((base / "topcow").glob("cow_labels_*.nii*")):
        out.append((f"topcow-{f.name.split('.')[0].replace('cow_labels_', '')}", "label",
                    {"label": f, "modality": "mra"}))
    for f in sorted((base / "parse").glob("*_label.nii*")):
        out.append((f"parse-{f.name.split('_')[0]}", "label", {"label": f, "modality": "cta-lung", "mesh": False}))
    for d in sorted(base.glob("vmr-*")):
        if (d / "image.mha").is_file():
            out.append((d.name, "vmr", {"dir": d}))
    for f in sorted((base / "topcow").glob("mra_crop.mha")):
        out.append(("topcow-mra-crop", "image", {"image": f}))
    return out


def _surface_layers(result, truth_vf=None):
    if result.surface is not None:
        lv = result.surface.levels[-1]
        f, _ = lv.triangulate()
        v = lv.vertices
    else:
        v, f = result.isosurface_vertices, result.isosurface_faces
    layers = [{"vertices": v, "faces": f, "color": (0.85, 0.25, 0.22), "opacity": 1.0}]
    if truth_vf is not None:
        layers.append({"vertices": truth_vf[0], "faces": truth_vf[1], "color": (0.3, 0.45, 0.85), "opacity": 0.3})
    return layers


def _params(mesh: bool, levels: int):
    from recon.reconstruct import ReconstructParams

    return ReconstructParams(mesh_levels=levels if mesh else None)


def run_case(name, kind, spec, out: Path, *, levels: int, seed: int = 0) -> dict:
    from recon import label_eval as LE
    from recon.graph_io import read_graph
    from recon.reconstruct import MeshStageError, reconstruct
    from recon.render_vtk import render_surfaces_png
    from recon.volume import read_volume

    row = {"case": name, "kind": kind}
    if kind == "label":
        label = read_volume(spec["label"])
        model = LE.SCAN_MODELS[spec["modality"]]
        scan = LE.simulate_scan(label, model=model, seed=seed)
        p = _params(spec.get("mesh", True), levels)
        t0 = time.perf_counter()
        try:
            res = reconstruct(scan, p)
        except MeshStageError as e:
            res = e.result
            row["mesh_error"] = str(e)
        row["wall_seconds"] = round(time.perf_counter() - t0, 2)
        row.update(LE.score_against_mask(res, label))
        row["modality"] = spec["modality"]
        row["threshold_peer"] = LE.threshold_baseline(scan, model=model)
        truth_vf = LE.mask_surface(label)
    elif kind == "vmr":
        d = spec["dir"]
        image = read_volume(d / "image.mha", units="cm")
        seg = read_volume(d / "segmentation.mha", units="cm")
        ref = read_graph(d / "centerlines.vtp", units="cm")
        # the seed: the middle of the VMTK branch of largest median radius (the aorta)
        b = max(ref.branches.values(), key=lambda b: float(np.median(b.radii)))
        seed_pt = tuple(float(v) for v in b.points[len(b.points) // 2])
        p = replace(_params(True, levels), seeds_mm=(seed_pt,))
        t0 = time.perf_counter()
        try:
            res = reconstruct(image, p)
        except MeshStageError as e:
            res = e.result
            row["mesh_error"] = str(e)
        row["wall_seconds"] = round(time.perf_counter() - t0, 2)
        row["seed_mm"] = [round(v, 2) for v in seed_pt]
        row.update(LE.score_against_mask(res, seg))
        row["vmtk_centerlines"] = LE.score_centerlines(res.graph, ref, mask_volume=seg)
        row["reference_graph"] = ref.summary()
        truth_vf = LE.mask_surface(seg)
    else:
        image = read_volume(spec["image"])
        t0 = time.perf_counter()
        try:
            res = reconstruct(image, _params(True, levels))
        except MeshStageError as e:
            res = e.result
            row["mesh_error"] = str(e)
        row["wall_seconds"] = round(time.perf_counter() - t0, 2)
        row.update({"graph": res.graph.summary(), "cycles": res.graph.cycle_count(),
                    "components": res.report["graph"]["components"],
                    "segmentation": LE.mask_topology(res.phi < 0),
                    "seconds": res.report["seconds_total"], "peak_rss_mb": res.report["peak_rss_mb"]})
        truth_vf = None
    row["warnings"] = res.report.get("warnings", [])
    L = res.report["stages"].get("levelset", {})
    row["levelset"] = {k: v for k, v in L.items() if k.startswith(("topology", "thin_vessel_voxels", "thin_vessel_loop",
                                                                  "vessel_", "init_", "inside_", "seeds"))}
    row["stage_seconds"] = {k: v.get("seconds") for k, v in res.report["stages"].items()}
    png = out / f"{name}.png"
    title = f"{name}: ours (red)" + (", truth (blue, translucent)" if truth_vf is not None else "")
    render_surfaces_png(_surface_layers(res, truth_vf), png, title=title)
    row["picture"] = png.name
    (out / f"{name}.json").write_text(json.dumps(row, indent=1, default=float))
    return row

def _tree_cases(paths, *, sample: int, seed: int, all_trees: bool):
    """(name, "tree", spec) of the SWC trees: a folder's seeded sample (or all), files as given."""
    out = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            files = sorted(p.glob("*.swc"))
            if not all_trees and len(files) > sample:
                rng = np.random.default_rng(seed)
                files = [files[i] for i in sorted(rng.choice(len(files), size=sample, replace=False))]
        else:
            files = [p]
        out += [(f"brava-{f.stem}", "tree", {"swc": f}) for f in files]
    return out


def _where_extra(res, truth) -> dict:
    """Where our extra topology is: the components beyond the largest (size, distance to the
    largest, share inside the truth mask) and the branches of our cycles outside the truth."""
    from scipy.spatial import cKDTree

    from recon import label_eval as LE

    g = res.graph
    comps = g.components()
    info = {}
    if len(comps) > 1:
        def pts(bids):
            p = [g.branches[b].points for b in bids]
            return np.concatenate(p) if p else np.zeros((0, 3))
        sizes = [(float(sum(g.branches[b].length for b in bids)), i) for i, (_nodes, bids) in enumerate(comps) if bids]
        sizes.sort(reverse=True)
        main = cKDTree(pts(comps[sizes[0][1]][1]))
        m = np.asarray(truth.label.array) > 0
        extra = []
        for length, i in sizes[1:]:
            p = pts(comps[i][1])
            if not len(p):
                continue
            extra.append({"length_mm": round(length, 2), "gap_to_main_mm": round(float(main.query(p)[0].min()), 2),
                          "inside_mask": round(float(np.mean(LE._inside(truth.label, m, p))), 3),
                          "median_radius_mm": round(float(np.median(np.concatenate(
                              [g.branches[b].radii for b in comps[i][1]]))), 3),
                          "at_mm": [round(float(v), 1) for v in p[len(p) // 2]]})
        info["extra_components"] = extra[:10]
    info["links"] = _links(res.graph, truth)
    return info


def _links(g, truth, *, max_links: int = 20) -> list:
    """The branches of our cycles that join two vessels which the traced tree joins only far
    away (the tree's path between the SWC samples nearest the branch's ends is more than
    3 times their distance + 5 mm): each with its length, radius, the share of it inside the
    truth mask (1.0: the truth's own tubes overlap there, a loop the mask counts too; less: a
    bridge across a gap of the truth, ours) and how far out of the true lumen (the round
    cones' union) it goes at most."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    from recon import label_eval as LE
    from recon.lumen import lumen_sdf

    s = truth.samples
    xyz, par = np.asarray(s["xyz"], float), np.asarray(s["parent"])
    c = np.nonzero(par >= 0)[0]
    w = np.linalg.norm(xyz[c] - xyz[par[c]], axis=1) + 1e-9
    G = coo_matrix((w, (c, par[c])), shape=(len(xyz), len(xyz))).tocsr()
    kd = cKDTree(xyz)
    m = np.asarray(truth.label.array) > 0
    comps = g.components()
    out = []
    for _nodes, bids in comps:
        if not bids:
            continue
        for b in bids:  # a branch lies on a cycle when the component stays connected without it
            br = g.branches[b]
            if br.source == br.target:
                on_cycle = True
            else:
                adj = {}
                for o in bids:
                    if o != b:
                        ob = g.branches[o]
                        adj.setdefault(ob.source, []).append(ob.target)
                        adj.setdefault(ob.target, []).append(ob.source)
                seen, stack = {br.source}, [br.source]
                while stack:
                    for v in adj.get(stack.pop(), []):
                        if v not in seen:
                            seen.add(v)
                            stack.append(v)
                on_cycle = br.target in seen
            if not on_cycle:
                continue
            p = np.asarray(br.points, float)
            ia, ib = kd.query(p[0])[1], kd.query(p[-1])[1]
            geo = float(dijkstra(G, directed=False, indices=int(ia), limit=1e4)[ib])
            eu = float(np.linalg.norm(xyz[ia] - xyz[ib]))
            if not geo > 3.0 * eu + 5.0:
                continue
            inside = float(np.mean(LE._inside(truth.label, m, p)))
            out_mm = round(float(np.max(lumen_sdf(p, truth.lumen))), 3)  # deepest point outside the true lumen
            out.append({"branch": int(b), "length_mm": round(br.length, 2),
                        "median_radius_mm": round(float(np.median(br.radii)), 3),
                        "inside_mask": round(inside, 3), "tree_path_mm": round(geo, 1), "apart_mm": round(eu, 2),
                        "outside_lumen_mm": out_mm, "at_mm": [round(float(v), 1) for v in p[len(p) // 2]]})
    out.sort(key=lambda d: d["inside_mask"])
    return out[:max_links]


def run_tree(name, spec, out: Path, *, seed: int = 0, picture: bool = True, thin_vessel_sd="default") -> dict:
    """One traced tree as a head CTA: voxelise, scan, reconstruct (no mesh), score, picture.
    ``thin_vessel_sd``: the level set's thin-vessel completion (``"default"``, a number, None = off)."""
    import resource

    from recon import label_eval as LE
    from recon.reconstruct import ReconstructParams, reconstruct
    from recon.render_vtk import render_surfaces_png
    from recon.tree_scan import scan_tree, score_tree, voxelise_tree

    row = {"case": name, "kind": "tree", "swc": str(spec["swc"])}
    t0 = time.perf_counter()
    truth = voxelise_tree(spec["swc"])
    scan = scan_tree(truth, model="cta", seed=seed)
    row["voxelise_scan_seconds"] = round(time.perf_counter() - t0, 2)
    t0 = time.perf_counter()
    p = ReconstructParams(mesh_levels=None)
    if thin_vessel_sd != "default":
        p = replace(p, levelset=replace(p.levelset, thin_vessel_sd=thin_vessel_sd))
        row["thin_vessel_sd"] = thin_vessel_sd
    res = reconstruct(scan, p)
    row["wall_seconds"] = round(time.perf_counter() - t0, 2)
    del scan
    row.update(score_tree(res, truth, surface=True))
    row["modality"] = "cta (head: +350 HU on +40 HU)"
    row["where_extra"] = _where_extra(res, truth)
    row["warnings"] = res.report.get("warnings", [])
    L = res.report["stages"].get("levelset", {})
    row["levelset"] = {k: v for k, v in L.items() if k.startswith(("topology", "thin_vessel_voxels", "thin_vessel_loop",
                                                                  "vessel_", "init_", "inside_", "seeds"))}
    row["stage_seconds"] = {k: v.get("seconds") for k, v in res.report["stages"].items()}
    row["process_peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
    if picture:
        png = out / f"{name}.png"
        truth_vf = LE.mask_surface(truth.label)
        render_surfaces_png(_surface_layers(res, truth_vf), png,
                            title=f"{name} as head CTA: ours S0 (red), true lumen mask (blue, translucent)")
        row["picture"] = png.name
    (out / f"{name}.json").write_text(json.dumps(row, indent=1, default=float))
    return row


TREE_HEADER = ("| tree | cycles ours / mask b1 (extra) | components ours / mask / true trees | SWC recall r >= 0.6 mm: "
               "branches (length) | mask-skeleton recall r >= 0.5 | precision | centreline err mm | "
               "S0 RMS mm ours->truth / truth->ours | s | peak MB |\n"
               "|---|---|---|---|---|---|---|---|---|---|")


def _fmt_tree(row) -> str:
    r = row["swc_recall"]
    s = row.get("surface_rms_mm") or {}
    rec05 = row["recall"].get("r>=0.5", {}).get("recall")
    return (f"| {row['case']} | {row['cycles']} / {row['truth_b1']} ({row['extra_cycles']:+d}) | "
            f"{row['components']} / {row['truth_components']} / {row['true_trees']} | "
            f"{r['branches_found']} of {r['branches']} = {r['branch_recall']:.3f} ({r['length_recall']:.3f}) | "
            f"{'-' if rec05 is None else f'{rec05:.3f}'} | {row['precision_dilated_1voxel']:.3f} | "
            f"{row['centerline_error_mm']['mean']:.3f} | "
            f"{s.get('ours_to_truth', '-')} / {s.get('truth_to_ours', '-')} | {row['seconds']:.1f} | "
            f"{row['peak_rss_mb']:.0f} |")


def _worst_tree(rows) -> str:
    """The worst tree (most extra loops and components, then lowest recall) and its cause."""
    w = max(rows, key=lambda r: (max(r["extra_cycles"], 0) + max(r["extra_components"], 0),
                                 -(r["swc_recall"]["branch_recall"] or 0.0), r["seconds"]))
    r = w["swc_recall"]
    bits = [f"worst tree {w['case']}: {w['extra_cycles']:+d} cycles beyond the mask's b1 = {w['truth_b1']}, "
            f"{w['extra_components']:+d} components, {r['branches_found']} of {r['branches']} branches r >= 0.6 mm, "
            f"{w['seconds']:.0f} s"]
    ex = w.get("where_extra", {}).get("extra_components", [])
    if ex:
        e = ex[0]
        bits.append(f"largest extra component {e['length_mm']} mm long, median radius {e['median_radius_mm']} mm, "
                    f"{e['gap_to_main_mm']} mm from the tree, {100 * e['inside_mask']:.0f} % inside the mask")
    if r["missed"]:
        m = r["missed"][0]
        bits.append(f"longest missed branch {m['length_mm']} mm, median radius {m['median_radius_mm']} mm, "
                    f"{100 * m['found_share']:.0f} % found, at {m['middle_mm']}")
    return "; ".join(bits)



def _fmt(row) -> str:
    def g(d, *ks):
        for k in ks:
            if not isinstance(d, dict) or k not in d:
                return None
            d = d[k]
        return d

    def f(v, nd=2):
        return "-" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else str(v))

    rec = g(row, "recall", "r>=0.5", "recall") if "topcow" in row["case"] else g(row, "recall", "r>=1", "recall")
    return (f"| {row['case']} | {f(row.get('cycles'))} / {f(row.get('truth_b1'))} ({f(row.get('truth_vessel_loops'))}) | "
            f"{f(g(row, 'segmentation', 'b1'))} | {f(g(row, 'threshold_peer', 'b1'))} | "
            f"{f(row.get('components'))} / {f(row.get('truth_components'))} | {f(rec, 3)} | "
            f"{f(row.get('precision_dilated_1voxel'), 3)} | {f(g(row, 'centerline_error_mm', 'mean'), 3)} | "
            f"{f(g(row, 'surface_rms_mm', 'ours_to_truth'), 3)} / {f(g(row, 'surface_rms_mm', 'truth_to_ours'), 3)} | "
            f"{f(row.get('seconds'), 1)} | {f(row.get('peak_rss_mb'), 0)} |")


HEADER = ("| case | cycles ours / truth b1 (truth's graph loops) | our mask b1 | threshold b1 | components ours / truth | recall | "
          "precision | centreline err mm | surface RMS mm ours->truth / truth->ours | s | peak MB |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("target", nargs="?", default=None,
                    help="a folder of cases (../shared/data or ../shared/data/real) or one label map")
    ap.add_argument("--trees", action="append", default=[],
                    help="a folder of SWC trees (mm) or one SWC file: the whole-brain head-CTA population (repeatable)")
    ap.add_argument("--sample", type=int, default=3, help="trees drawn from each --trees folder (default 3)")
    ap.add_argument("--all", action="store_true", help="every tree of each --trees folder")
    ap.add_argument("--seed", type=int, default=0, help="seed of the tree sample and of the scans' noise")
    ap.add_argument("--no-pictures", action="store_true", help="trees: skip the PNGs")
    ap.add_argument("--thin-vessel-sd", default="default",
                    help="trees: the level set's thin-vessel completion, noise SDs or 'off' (default: the library's)")
    ap.add_argument("--out", default="bench_real_out", help="folder of the pictures and per-case JSON")
    ap.add_argument("--cases", default=None, help="comma-separated name prefixes to run (default all)")
    ap.add_argument("--modality", default=None, help="for a single label map: mra, cta, cta-lung")
    ap.add_argument("--levels", type=int, default=1, help="Catmull-Clark levels of the mesh (default 1)")
    ap.add_argument("--json", default=None, help="write every row to this file")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = _cases(Path(args.target), args.modality) if args.target else []
    if args.cases:
        pre = [c.strip() for c in args.cases.split(",") if c.strip()]
        cases = [c for c in cases if any(c[0].startswith(p) for p in pre)]
    trees = _tree_cases(args.trees, sample=args.sample, seed=args.seed, all_trees=args.all)
    if not cases and not trees:
        print(f"bench_real: no case found under {args.target} {args.trees}", file=sys.stderr)
        return 2
    rows = []
    if trees:
        print(TREE_HEADER)
        trows = []
        for name, _kind, spec in trees:
            tv = args.thin_vessel_sd
            tv = "default" if tv == "default" else (None if tv == "off" else float(tv))
            row = run_tree(name, spec, out, seed=args.seed, picture=not args.no_pictures, thin_vessel_sd=tv)
            trows.append(row)
            print(_fmt_tree(row), flush=True)
        print(_worst_tree(trows), flush=True)
        rows += trows
    if cases:
        print(HEADER)
    for name, kind, spec in cases:
        row = run_case(name, kind, spec, out, levels=args.levels)
        rows.append(row)
        print(_fmt(row), flush=True)
        if "vmtk_centerlines" in row:
            v = row["vmtk_centerlines"]
            print(f"|   {name} vs VMTK: {100 * v['reference_within_tol']:.1f} % of VMTK's centreline within 1 mm of "
                  f"ours; {100 * v['ours_inside_mask']:.1f} % of ours inside the segmentation |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
