"""Evaluation of the reconstruction on real anatomy: expert label maps scanned with their own header.

A label map (TopCoW's circle of Willis, PARSE's pulmonary arteries, a Vascular Model
Repository segmentation) is a truth of real anatomy but carries no image. It is scanned
(:func:`simulate_scan`: the mask blurred by a Gaussian PSF of the modality's resolution, the
modality's intensities, Gaussian noise), reconstructed, and the result is scored against
the mask (:func:`score_against_mask`):

* topology: the graph's cycles and components against the mask's Betti numbers and against
  the loops of the mask that a graph keeps (:func:`truth_vessel_loops`)
  (:func:`mask_topology`: ``b0`` 26-connected components, ``b1`` independent loops from the
  Euler characteristic, ``b2`` enclosed cavities), and the same numbers of our own
  segmentation, which tells whether a loop was lost by the level set or later;
* recall: the share of the mask's skeleton (:func:`mask_skeleton`) within ``tol_mm`` of our
  centreline, per radius class (the radius being the skeleton point's distance to the
  mask's boundary);
* precision: the share of our centreline inside the mask dilated by one voxel;
* centreline error: distance from our centreline to the mask's skeleton (mean, 95th percentile);
* surface: RMS distance both ways between our surface and the mask's marching-cubes surface
  (:func:`recon.metrics.surface_distance`, exact point to triangle);
* seconds and peak memory (the reconstruction's report).

A reference centreline (VMTK's) is scored by :func:`score_centerlines`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["ScanModel", "SCAN_MODELS", "simulate_scan", "mask_topology", "mask_skeleton", "mask_surface",
           "centerline_samples", "score_against_mask", "truth_vessel_loops", "score_centerlines", "threshold_baseline",
           "RADIUS_CLASSES_MM"]

#: Radius classes (mm) of the recall: ``[lo, hi)``.
RADIUS_CLASSES_MM = ((0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, np.inf))


@dataclass(frozen=True)
class ScanModel:
    """How a modality shows a vessel mask.

    Attributes
    ----------
    vessel, background : float
        Intensity of the lumen and of the tissue around it (TOF-MRA: arbitrary units; CTA: HU).
    noise_sd : float
        SD of the additive Gaussian noise (same units).
    psf_voxels : float
        SD of the Gaussian point-spread function, in voxels of each axis (0.5: half a voxel).
    """

    vessel: float
    background: float
    noise_sd: float
    psf_voxels: float = 0.5


#: Scans of a label map: TOF-MRA (bright blood ~700 on tissue ~150), CTA in HU on lung or soft tissue.
SCAN_MODELS = {
    "mra": ScanModel(vessel=700.0, background=150.0, noise_sd=30.0),
    "cta-lung": ScanModel(vessel=350.0, background=-850.0, noise_sd=20.0),
    "cta": ScanModel(vessel=350.0, background=40.0, noise_sd=20.0),
}


def simulate_scan(label, *, model: ScanModel | str = "mra", seed: int = 0, occupancy: np.ndarray | None = None):
    """Scan a label map with its own header.

    Parameters
    ----------
    label : recon.volume.Volume
        Label map (any non-zero value is vessel), mm.
    model : ScanModel or str
        A :class:`ScanModel` or a key of :data:`SCAN_MODELS`.
    seed : int
        Seed of the noise.
    occupancy : (nz, ny, nx) array of 0..1, optional
        The share of each voxel inside the vessel (a sub-voxel truth, e.g.
        :func:`recon.tree_scan.voxelise_tree`'s), scanned instead of the binary mask.

    Returns
    -------
    recon.volume.Volume
        float32 image on the label's grid.
    """
    from scipy import ndimage as ndi

    if isinstance(model, str):
        if model not in SCAN_MODELS:
            raise InputError(f"model={model!r}: expected one of {sorted(SCAN_MODELS)} or a ScanModel")
        model = SCAN_MODELS[model]
    mask = np.asarray(label.array) > 0
    if not mask.any():
        raise InputError(f"{label.source}: the label map has no vessel voxel")
    if occupancy is not None:
        occupancy = np.asarray(occupancy, np.float32)
        if occupancy.shape != mask.shape:
            raise InputError(f"occupancy shape {occupancy.shape} differs from the label's {mask.shape}")
        img = ndi.gaussian_filter(np.clip(occupancy, 0.0, 1.0), sigma=float(model.psf_voxels), mode="nearest")
    else:
        img = ndi.gaussian_filter(mask.astype(np.float32), sigma=float(model.psf_voxels), mode="nearest")
    img *= np.float32(model.vessel - model.background)
    img += np.float32(model.background)
    rng = np.random.default_rng(seed)
    for z in range(img.shape[0]):  # slice by slice: no volume of float64 noise
        img[z] += rng.standard_normal(img.shape[1:], dtype=np.float32) * np.float32(model.noise_sd)
    return label.with_array(img, source=f"{label.source} scanned as {model}")


def mask_topology(mask: np.ndarray) -> dict:
    """Betti numbers of a binary mask (26-connected object, 6-connected background).

    Returns
    -------
    dict
        ``b0`` (components), ``b1`` (independent loops: tunnels), ``b2`` (enclosed cavities),
        ``euler`` (characteristic).
    """
    from scipy import ndimage as ndi
    from skimage.measure import euler_number

    m = np.asarray(mask, bool)
    if not m.any():
        return {"b0": 0, "b1": 0, "b2": 0, "euler": 0}
    box = _bbox(m, pad=1)
    sub = np.pad(m[box], 1)
    b0 = int(ndi.label(sub, structure=np.ones((3, 3, 3), bool))[1])
    b2 = int(ndi.label(~sub, structure=ndi.generate_binary_structure(3, 1))[1]) - 1
    chi = int(euler_number(sub, connectivity=3))
    return {"b0": b0, "b1": int(b0 + b2 - chi), "b2": b2, "euler": chi}


def _bbox(m: np.ndarray, pad: int = 0):
    idx = np.argwhere(m)
    lo = np.maximum(idx.min(axis=0) - pad, 0)
    hi = np.minimum(idx.max(axis=0) + pad + 1, m.shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def mask_skeleton(label) -> tuple[np.ndarray, np.ndarray]:
    """Skeleton of a label map (scikit-image's 3-D thinning, independent of :mod:`recon.skeleton`).

    Returns
    -------
    points : (n, 3) float64, mm (LPS)
    radii : (n,) float64, mm
        Distance from each skeleton voxel to the mask's boundary (the anisotropic spacing respected).
    """
    from scipy import ndimage as ndi
    from skimage.morphology import skeletonize

    m = np.asarray(label.array) > 0
    box = _bbox(m, pad=1)
    sub = m[box]
    sk = skeletonize(sub) > 0
    edt = ndi.distance_transform_edt(np.pad(sub, 1), sampling=label.spacing_zyx)[1:-1, 1:-1, 1:-1]
    idx = np.argwhere(sk)
    off = np.array([s.start for s in box])
    return label.zyx_to_physical(idx + off), edt[sk].astype(np.float64)


def mask_surface(label, *, level: float = 0.5):
    """The marching-cubes surface of a label map, mm (LPS): ``(vertices (n, 3), faces (t, 3))``."""
    from skimage.measure import marching_cubes

    m = np.asarray(label.array) > 0
    box = _bbox(m, pad=1)
    sub = np.pad(m[box].astype(np.float32), 1)
    v, f, _n, _ = marching_cubes(sub, level=level)
    off = np.array([s.start for s in box], float) - 1.0
    return label.zyx_to_physical(v + off), f.astype(np.int64)


def centerline_samples(graph, *, step_mm: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Points along every branch of ``graph`` at most ``step_mm`` apart, with their radii (mm)."""
    pts, rad = [], []
    for b in graph.branches.values():
        p, r = np.asarray(b.points, float), np.asarray(b.radii, float)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        k = np.maximum(1, np.ceil(seg / step_mm).astype(int))
        for i in range(len(seg)):
            t = np.arange(k[i])[:, None] / k[i]
            pts.append(p[i] + t * (p[i + 1] - p[i]))
            rad.append(r[i] + t[:, 0] * (r[i + 1] - r[i]))
        pts.append(p[-1:])
        rad.append(r[-1:])
    if not pts:
        return np.zeros((0, 3)), np.zeros(0)
    return np.concatenate(pts), np.concatenate(rad)


def _inside(volume, mask: np.ndarray, points: np.ndarray) -> np.ndarray:
    idx = np.rint(volume.physical_to_zyx(points)).astype(np.int64)
    ok = np.all((idx >= 0) & (idx < np.array(mask.shape)), axis=1)
    out = np.zeros(len(points), bool)
    out[ok] = mask[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    return out


def truth_vessel_loops(label, *, min_leaf_mm: float = 5.0) -> int:
    """The loops of a label map that the graph stage keeps: cycles of the graph of its own
    skeleton (:mod:`recon.skeleton`) after leaf pruning and the collapse of parallel pairs
    shorter than ``min_leaf_mm`` (tunnels a few voxels long: a hole in a label, two touching
    tubes). The mask's first Betti number counts those too."""
    from .centerline import collapse_bubbles, prune_leaves, skeleton_to_graph
    from .skeleton import skeletonize

    m = np.asarray(label.array) > 0
    skel, dist, _ = skeletonize(m, spacing_zyx=label.spacing_zyx)
    g = skeleton_to_graph(skel, dist, label)
    prune_leaves(g, min_leaf_mm=min_leaf_mm)
    if collapse_bubbles(g, max_mm=min_leaf_mm):
        prune_leaves(g, min_leaf_mm=min_leaf_mm)
    return int(g.cycle_count())


def threshold_baseline(image, label_mask: np.ndarray | None = None, *, level: float | None = None,
                       model: ScanModel | None = None) -> dict:
    """The peer in the same run: a plain threshold of the scan halfway between tissue and vessel
    (``level``, or the model's midpoint), its Betti numbers."""
    if level is None:
        if model is None:
            raise InputError("threshold_baseline: give level= or model=")
        level = 0.5 * (model.vessel + model.background)
    m = np.asarray(image.array) >= level
    return {"level": float(level), **mask_topology(m)}


def score_against_mask(result, label, *, tol_mm: float = 1.0, surface_step_mm: float | None = None,
                       surface: bool = True) -> dict:
    """Score a :class:`~recon.reconstruct.ReconstructResult` against the label map it was scanned from.

    Parameters
    ----------
    result : ReconstructResult
    label : recon.volume.Volume
        The truth (non-zero = vessel) on the scan's grid.
    tol_mm : float
        A truth skeleton point is found when our centreline passes within this distance.
    surface_step_mm : float, optional
        Sampling step of the surface distances (default: half the smallest voxel).
    surface : bool
        Measure the surface distances (False: the ``surface_*`` entries are None).

    Returns
    -------
    dict
        See the module's description; lengths in mm.
    """
    from scipy import ndimage as ndi
    from scipy.spatial import cKDTree

    from .metrics import surface_distance

    t0 = time.perf_counter()
    truth = np.asarray(label.array) > 0
    g = result.graph
    summ = g.summary()
    topo_truth = mask_topology(truth)
    topo_ours = mask_topology(result.phi < 0)
    sk_pts, sk_r = mask_skeleton(label)
    ours, _ = centerline_samples(g, step_mm=min(0.25, 0.5 * float(min(label.spacing))))
    if len(ours) == 0:
        raise InputError("score_against_mask: the graph has no centreline")
    d_truth_to_ours = cKDTree(ours).query(sk_pts)[0]
    d_ours_to_truth = cKDTree(sk_pts).query(ours)[0]
    recall = {}
    for lo, hi in RADIUS_CLASSES_MM:
        sel = (sk_r >= lo) & (sk_r < hi)
        key = f"r{lo:g}-{hi:g}" if np.isfinite(hi) else f"r>={lo:g}"
        recall[key] = {"points": int(sel.sum()),
                       "recall": round(float(np.mean(d_truth_to_ours[sel] <= tol_mm)), 4) if sel.any() else None}
    for lo in (0.5, 1.0):
        sel = sk_r >= lo
        recall[f"r>={lo:g}"] = {"points": int(sel.sum()),
                                "recall": round(float(np.mean(d_truth_to_ours[sel] <= tol_mm)), 4) if sel.any()
                                else None}
    dil = ndi.binary_dilation(truth, structure=np.ones((3, 3, 3), bool))
    precision = float(np.mean(_inside(label, dil, ours)))
    inside_strict = float(np.mean(_inside(label, truth, ours)))
    which, sd = None, None
    if surface:
        tv, tf = mask_surface(label)
        if result.surface is not None:
            sf, _ = result.surface.levels[-1].triangulate()
            sv = result.surface.levels[-1].vertices
            which = f"smooth surface L{len(result.surface.levels) - 1}"
        else:
            sv, sf = result.isosurface_vertices, result.isosurface_faces
            which = "S0 (level-set iso-surface; not meshed)"
        step = surface_step_mm if surface_step_mm is not None else 0.5 * float(min(label.spacing))
        sd = surface_distance((sv, sf), (tv, tf), step_mm=step, min_samples=20_000, max_samples=400_000)
    vox = float(min(label.spacing))
    return {
        "truth": {**topo_truth, "skeleton_points": int(len(sk_pts))},
        "segmentation": topo_ours,
        "graph": summ,
        "cycles": summ["cycles"], "truth_b1": topo_truth["b1"],
        "truth_vessel_loops": truth_vessel_loops(label),
        "components": summ["components"], "truth_components": topo_truth["b0"],
        "recall_tol_mm": tol_mm, "recall": recall,
        "precision_dilated_1voxel": round(precision, 4), "inside_mask": round(inside_strict, 4),
        "centerline_error_mm": {"mean": round(float(d_ours_to_truth.mean()), 4),
                                "p95": round(float(np.percentile(d_ours_to_truth, 95)), 4)},
        "surface": which,
        "surface_rms_mm": None if sd is None else {"ours_to_truth": round(sd.forward.rms, 4),
                                                   "truth_to_ours": round(sd.backward.rms, 4)},
        "surface_rms_voxels": None if sd is None else {"ours_to_truth": round(sd.forward.rms / vox, 3),
                                                       "truth_to_ours": round(sd.backward.rms / vox, 3)},
        "surface_max_mm": None if sd is None else {"ours_to_truth": round(sd.forward.max, 3),
                                                   "truth_to_ours": round(sd.backward.max, 3)},
        "seconds": result.report.get("seconds_total"),
        "peak_rss_mb": result.report.get("peak_rss_mb"),
        "seconds_scoring": round(time.perf_counter() - t0, 2),
    }


def score_centerlines(graph, reference, *, tol_mm: float = 1.0, mask_volume=None) -> dict:
    """Score our centreline against a reference centreline graph (e.g. VMTK's).

    Parameters
    ----------
    graph, reference : VascularGraph
        Ours and the reference, same frame (mm).
    tol_mm : float
        A reference point is found when ours passes within this distance.
    mask_volume : recon.volume.Volume, optional
        The expert segmentation (non-zero inside): the share of our centreline inside it.

    Returns
    -------
    dict
        ``reference_within_tol`` (share of the reference's length), ``ours_within_tol``, the
        mean distance of the reference to ours, and ``ours_inside_mask`` when a mask is given.
    """
    from scipy.spatial import cKDTree

    ours, _ = centerline_samples(graph)
    ref, _ = centerline_samples(reference)
    d_ref = cKDTree(ours).query(ref)[0]
    d_ours = cKDTree(ref).query(ours)[0]
    out = {"tol_mm": tol_mm, "reference_within_tol": round(float(np.mean(d_ref <= tol_mm)), 4),
           "ours_within_tol_of_reference": round(float(np.mean(d_ours <= tol_mm)), 4),
           "reference_to_ours_mean_mm": round(float(d_ref.mean()), 4),
           "reference_length_mm": round(reference.total_length(), 2), "ours_length_mm": round(graph.total_length(), 2)}
    if mask_volume is not None:
        m = np.asarray(mask_volume.array) > 0
        out["ours_inside_mask"] = round(float(np.mean(_inside(mask_volume, m, ours))), 4)
    return out
