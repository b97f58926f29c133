"""A traced tree (SWC) voxelised as a scan: the true lumen on a scanner's grid, scanned and scored.

A BraVa tree is a hand-traced centreline with radii, not a scan. Its true lumen is the union of
round cones between each sample and its parent (:mod:`recon.lumen`). :func:`voxelise_tree`
puts that union on a head-CTA grid (0.45 x 0.45 x 0.6 mm by default, the tree's bounding box
plus a margin):

* the **truth mask**: a voxel is vessel when its centre lies in the union, or when the tree's
  axis passes through it (a traced vessel thinner than a voxel still shows in a CTA as a
  partial-volume trace, and the axis rule keeps each traced tree one 26-connected component);
* the **occupancy**: the share of ``supersample**3`` sub-voxel points inside the union (the
  partial volume a scanner integrates), which :func:`scan_tree` scans with
  :func:`recon.label_eval.simulate_scan` (PSF, the modality's intensities, noise).

The traced trees have no cycle, but their tubes overlap where vessels touch or cross, so the
mask can have loops (:func:`recon.label_eval.mask_topology`'s ``b1``): only the loops of a
reconstruction beyond the mask's count are the method's. :func:`score_tree` adds to
:func:`recon.label_eval.score_against_mask` the recall of the tree's own SWC centreline (per
branch of the traced tree and per length, by radius) and the extra loops and components.
All lengths are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .lumen import RoundCones, round_cone_sdf

__all__ = ["HEAD_CTA_SPACING", "TreeTruth", "swc_subtree", "voxelise_tree", "scan_tree", "swc_recall", "score_tree"]

#: Head-CTA grid of issue 20, mm along x, y, z.
HEAD_CTA_SPACING = (0.45, 0.45, 0.6)


@dataclass
class TreeTruth:
    """A traced tree on a voxel grid.

    Attributes
    ----------
    label : recon.volume.Volume
        uint8 truth mask (1 = vessel), mm.
    occupancy : (nz, ny, nx) float32
        Share of each voxel inside the union of round cones (0..1).
    lumen : RoundCones
        The true lumen.
    samples : dict
        The SWC samples (``xyz``, ``radius``, ``parent`` row indices), mm.
    trees : int
        Number of roots (true trees) among the samples.
    source : str
    """

    label: object
    occupancy: np.ndarray
    lumen: RoundCones
    samples: dict
    trees: int
    source: str


def swc_subtree(samples: dict, root: int) -> dict:
    """The samples of ``samples`` (:func:`recon.graph_io.read_swc_samples`) downstream of row
    ``root``, ``root`` included and made a root; parents re-indexed."""
    par = np.asarray(samples["parent"])
    n = len(par)
    children = [[] for _ in range(n)]
    for i, p in enumerate(par):
        if p >= 0:
            children[p].append(i)
    keep, stack = [], [int(root)]
    while stack:
        i = stack.pop()
        keep.append(i)
        stack.extend(children[i])
    keep = np.array(sorted(keep))
    new = -np.ones(n, np.int64)
    new[keep] = np.arange(len(keep))
    p = par[keep]
    p = np.where(p >= 0, new[np.maximum(p, 0)], -1)
    p[keep == root] = -1
    return {"xyz": samples["xyz"][keep], "radius": samples["radius"][keep], "parent": p}


def _cones(samples: dict) -> RoundCones:
    par = np.asarray(samples["parent"])
    child = np.nonzero(par >= 0)[0]
    pp = par[child]
    xyz, rad = np.asarray(samples["xyz"], float), np.asarray(samples["radius"], float)
    deg = (par >= 0).astype(np.int64) + np.bincount(pp, minlength=len(xyz))
    if not len(child):
        raise InputError("voxelise_tree: the tree has no sample with a parent")
    # a lone root (a tree of one sample) is a sphere: p0 == p1
    lone = np.nonzero((par < 0) & (deg == 0))[0]
    p0 = np.concatenate([xyz[pp], xyz[lone]])
    p1 = np.concatenate([xyz[child], xyz[lone]])
    r0 = np.concatenate([rad[pp], rad[lone]])
    r1 = np.concatenate([rad[child], rad[lone]])
    return RoundCones(p0, p1, r0, r1, xyz[deg >= 3].copy(), xyz[deg == 1].copy())


def voxelise_tree(tree, *, spacing=HEAD_CTA_SPACING, margin_mm: float = 4.0, supersample: int = 3,
                  units: str = "mm", subtree_root: int | None = None) -> TreeTruth:
    """Voxelise a traced tree's true lumen on a grid of ``spacing`` (mm, x y z).

    Parameters
    ----------
    tree : path or dict
        An SWC file or samples as :func:`recon.graph_io.read_swc_samples` returns them.
    spacing : (3,) float
        Voxel size, mm along x, y, z (default the head CTA of issue 20).
    margin_mm : float
        Margin around the lumen's bounding box.
    supersample : int
        Odd number of sub-voxel points per axis of the occupancy (3: 27 per voxel; at most 3).
    units : str
        Length unit of the SWC file.
    subtree_root : int, optional
        Keep only the samples downstream of this row (a small part of a whole-brain tree).
    """
    from .graph_io import read_swc_samples
    from .volume import Volume

    if isinstance(tree, (str, Path)):
        samples = read_swc_samples(tree, units=units)
        source = str(tree)
    else:
        samples, source = tree, "samples"
    if subtree_root is not None:
        samples = swc_subtree(samples, subtree_root)
        source = f"{source} (subtree of row {subtree_root})"
    s = int(supersample)
    if s not in (1, 3):
        raise InputError(f"supersample={supersample!r}: expected 1 or 3")
    lumen = _cones(samples)
    sp = np.asarray(spacing, float).reshape(3)
    rmax = np.maximum(lumen.r0, lumen.r1)
    lo = np.minimum(lumen.p0, lumen.p1).min(axis=0) - rmax.max() - margin_mm
    hi = np.maximum(lumen.p0, lumen.p1).max(axis=0) + rmax.max() + margin_mm
    shape_xyz = np.ceil((hi - lo) / sp).astype(int) + 1
    nz, ny, nx = int(shape_xyz[2]), int(shape_xyz[1]), int(shape_xyz[0])
    bits = np.zeros((nz, ny, nx), np.uint32)  # one bit per sub-voxel point inside the union
    offs = (np.arange(s) - (s - 1) / 2.0) / s  # sub-voxel offsets in voxels
    sub = np.stack(np.meshgrid(offs, offs, offs, indexing="ij"), -1).reshape(-1, 3)  # (s^3, 3) zyx
    weights = (np.uint32(1) << np.arange(len(sub), dtype=np.uint32)).astype(np.uint32)
    centre_bit = np.uint32(1) << np.uint32(len(sub) // 2)
    sp_zyx = sp[::-1]
    a_zyx = (lumen.p0 - lo)[:, ::-1] / sp_zyx
    b_zyx = (lumen.p1 - lo)[:, ::-1] / sp_zyx
    ext = rmax[:, None] / sp_zyx + 1.0
    cmin = np.maximum(np.floor(np.minimum(a_zyx, b_zyx) - ext).astype(int), 0)
    cmax = np.minimum(np.ceil(np.maximum(a_zyx, b_zyx) + ext).astype(int) + 1, [nz, ny, nx])
    for i in range(len(lumen)):
        z0, y0, x0 = cmin[i]
        z1, y1, x1 = cmax[i]
        g = np.stack(np.meshgrid(np.arange(z0, z1), np.arange(y0, y1), np.arange(x0, x1), indexing="ij"), -1)
        pts = (g[..., None, :] + sub).reshape(-1, 3)  # zyx voxel units, (m * s^3, 3)
        xyz = pts[:, ::-1] * sp + lo
        n = len(xyz)
        d = round_cone_sdf(xyz, np.broadcast_to(lumen.p0[i], (n, 3)), np.broadcast_to(lumen.p1[i], (n, 3)),
                           np.broadcast_to(lumen.r0[i], n), np.broadcast_to(lumen.r1[i], n))
        inside = (d <= 0.0).reshape(g.shape[:3] + (len(sub),))
        if inside.any():
            bits[z0:z1, y0:y1, x0:x1] |= (inside * weights).sum(axis=-1, dtype=np.uint64).astype(np.uint32)
    # occupancy: popcount of the bits
    occ = np.zeros(bits.shape, np.float32)
    for k in range(len(sub)):
        occ += ((bits >> np.uint32(k)) & np.uint32(1)).astype(np.float32)
    occ /= np.float32(len(sub))
    mask = (bits & centre_bit) != 0
    del bits
    # the axis rule: every voxel the tree's axis passes through (steps under half the smallest voxel)
    L = np.linalg.norm(lumen.p1 - lumen.p0, axis=1)
    k = np.maximum(1, np.ceil(L / (0.5 * sp.min())).astype(int))
    t = np.concatenate([np.arange(kk + 1) / kk for kk in k])
    seg = np.repeat(np.arange(len(L)), k + 1)
    ax = a_zyx[seg] + t[:, None] * (b_zyx[seg] - a_zyx[seg])
    idx = np.clip(np.rint(ax).astype(int), 0, np.array([nz, ny, nx]) - 1)
    mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    label = Volume(mask.astype(np.uint8), spacing=sp, origin=lo, source=f"{source} voxelised")
    trees = int(np.sum(np.asarray(samples["parent"]) < 0))
    return TreeTruth(label, occ, lumen, samples, trees, source)


def scan_tree(truth: TreeTruth, *, model="cta", seed: int = 0):
    """Scan a voxelised tree (its occupancy) with :func:`recon.label_eval.simulate_scan`
    (default: head CTA, blood +350 HU on brain +40 HU, PSF half a voxel, noise SD 20 HU)."""
    from .label_eval import simulate_scan

    return simulate_scan(truth.label, model=model, seed=seed, occupancy=truth.occupancy)


def _branches(samples: dict):
    """The traced tree's branches: sample chains between junctions, leaves and roots (row lists)."""
    par = np.asarray(samples["parent"])
    n = len(par)
    nchild = np.bincount(par[par >= 0], minlength=n)
    children = [[] for _ in range(n)]
    for i, p in enumerate(par):
        if p >= 0:
            children[p].append(i)
    starts = [i for i in range(n) if par[i] < 0 or nchild[par[i]] != 1]
    out = []
    for i in starts:
        chain = [par[i]] if par[i] >= 0 else []
        j = i
        while True:
            chain.append(j)
            if nchild[j] != 1:
                break
            j = children[j][0]
        out.append(chain)
    return out


def swc_recall(graph, samples: dict, *, min_radius_mm: float = 0.6, tol_mm: float = 0.6,
               branch_share: float = 0.8, step_mm: float = 0.2) -> dict:
    """Recall of a traced tree's own centreline by a reconstructed graph.

    A point of the traced centreline (sampled every ``step_mm``) is found when our centreline
    passes within ``max(tol_mm, its radius)``; a traced branch (junction to junction) of median
    radius >= ``min_radius_mm`` is found when ``branch_share`` of its points are.

    Returns
    -------
    dict
        ``points`` / ``length_recall`` (share of the traced length of radius >= min found),
        ``branches`` / ``branches_found`` / ``branch_recall``, and ``missed`` (the missed
        branches' median radius, length and middle point, longest first, at most 10).
    """
    from scipy.spatial import cKDTree

    from .label_eval import centerline_samples

    ours, _ = centerline_samples(graph, step_mm=step_mm)
    if len(ours) == 0:
        raise InputError("swc_recall: the graph has no centreline")
    kd = cKDTree(ours)
    xyz, rad = np.asarray(samples["xyz"], float), np.asarray(samples["radius"], float)
    tot_pts = tot_found = 0
    nb = nf = 0
    missed = []
    for chain in _branches(samples):
        if len(chain) < 2:
            continue
        p, r = xyz[chain], rad[chain]
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        k = np.maximum(1, np.ceil(seg / step_mm).astype(int))
        q = np.concatenate([p[i] + (np.arange(k[i])[:, None] / k[i]) * (p[i + 1] - p[i]) for i in range(len(seg))]
                           + [p[-1:]])
        rq = np.concatenate([r[i] + (np.arange(k[i]) / k[i]) * (r[i + 1] - r[i]) for i in range(len(seg))] + [r[-1:]])
        ok = kd.query(q)[0] <= np.maximum(tol_mm, rq)
        big = rq >= min_radius_mm
        tot_pts += int(big.sum())
        tot_found += int((ok & big).sum())
        if float(np.median(rq)) >= min_radius_mm and seg.sum() > 0:
            nb += 1
            if ok.mean() >= branch_share:
                nf += 1
            else:
                missed.append({"median_radius_mm": round(float(np.median(rq)), 3),
                               "length_mm": round(float(seg.sum()), 2), "found_share": round(float(ok.mean()), 3),
                               "middle_mm": [round(float(v), 2) for v in q[len(q) // 2]]})
    missed.sort(key=lambda m: -m["length_mm"])
    return {"min_radius_mm": min_radius_mm, "tol_mm": f"max({tol_mm:g}, radius)",
            "points": tot_pts, "length_recall": round(tot_found / tot_pts, 4) if tot_pts else None,
            "branches": nb, "branches_found": nf, "branch_recall": round(nf / nb, 4) if nb else None,
            "missed": missed[:10]}


def score_tree(result, truth: TreeTruth, *, min_radius_mm: float = 0.6, surface: bool = True) -> dict:
    """Score a reconstruction of :func:`scan_tree`'s scan against the tree.

    :func:`recon.label_eval.score_against_mask` against the truth mask (cycles vs its ``b1``,
    components, the mask skeleton's recall, precision, centreline error, surface RMS), plus
    :func:`swc_recall` of the SWC centreline for radius >= ``min_radius_mm``, the true trees,
    and ``extra_cycles`` / ``extra_components`` (ours beyond the mask's, >= 0 is the method's).
    """
    from .label_eval import score_against_mask

    row = score_against_mask(result, truth.label, surface=surface)
    row["true_trees"] = truth.trees
    row["swc_recall"] = swc_recall(result.graph, truth.samples, min_radius_mm=min_radius_mm,
                                   tol_mm=float(max(truth.label.spacing)))
    row["extra_cycles"] = int(row["cycles"]) - int(row["truth_b1"])
    row["extra_components"] = int(row["components"]) - int(row["truth_components"])
    row["grid"] = {"shape_zyx": list(truth.label.shape), "spacing_mm": [float(v) for v in truth.label.spacing],
                   "vessel_voxels": int(np.count_nonzero(truth.label.array))}
    return row
