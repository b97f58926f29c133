"""Lumen proxies: one round cone per pair of consecutive cross-sections (runs merged within a
tolerance), the sections near joints, and how far the smooth surface lies from the union."""

from __future__ import annotations

import math

import numpy as np

from recon.errors import InputError

from ._geometry import (union_sdf_knn)
from ._geometry import _perp_basis
from ._proxy_types import LumenProxies, _check_sections

def _merge_runs(c, r, tol_mm, tol_frac=None, protect=None):
    """Indices of the cross-sections kept when merging runs (greedy, first fit).

    A run ``i..j`` becomes one cone when every dropped section ``k`` has centre offset from the
    cone axis plus radius error at most ``min(tol_mm, tol_frac * r_k)`` (whichever are given) and
    is not ``protect``-ed.
    """
    m = len(c)
    if (tol_mm is None and tol_frac is None) or m <= 2:
        return np.arange(m)
    tol_k = np.full(m, np.inf)
    if tol_mm is not None:
        tol_k = np.minimum(tol_k, tol_mm)
    if tol_frac is not None:
        tol_k = np.minimum(tol_k, tol_frac * r)
    keep = [0]
    i = 0
    while i < m - 1:
        j = i + 1
        while j + 1 < m:
            cand = j + 1
            a, b = c[i], c[cand]
            inner = np.arange(i + 1, cand)
            ab = b - a
            L2 = float(ab @ ab)
            t = np.clip((c[inner] - a) @ ab / max(L2, 1e-300), 0.0, 1.0)
            off = np.linalg.norm(c[inner] - (a + t[:, None] * ab), axis=1)
            rerr = np.abs(r[inner] - (r[i] + t * (r[cand] - r[i])))
            if np.all(off + rerr <= tol_k[inner]) and not (protect is not None and np.any(protect[inner])):
                j = cand
            else:
                break
        keep.append(j)
        i = j
    return np.asarray(keep)


def _distinct(c, r, rel=1e-6, bid=None):
    """Indices of sections that are not (nearly) on top of the previous kept one; ends kept,
    unless contained in their neighbour (below)."""
    keep = [0]
    for k in range(1, len(c)):
        if np.linalg.norm(c[k] - c[keep[-1]]) > rel * max(r[k], r[keep[-1]]):
            keep.append(k)
        elif k == len(c) - 1 and len(keep) > 1:
            keep[-1] = k
    if len(keep) < 2:
        which = "a branch" if bid is None else f"branch {bid}"
        raise InputError(f"sections: {which} has no two distinct cross-sections (centres {c[0]} .. {c[-1]}, "
                         f"{np.linalg.norm(c[-1] - c[0]):.3g} mm apart): its end nodes nearly coincide, merge them")
    # an end section whose sphere lies inside its neighbour's adds nothing to the lumen union (the
    # hull of the two is the bigger sphere), but a wall ring on it runs inward through that sphere
    # and leaves its far side bare (a demo phantom's loop closing in a 0.12 mm pinch opened a
    # 1.3 mm gap against a 0.889 mm wire): drop it, so the end, its dome or its opening, is the
    # bigger section
    def inside(i, j):
        return np.linalg.norm(c[keep[i]] - c[keep[j]]) + r[keep[i]] <= r[keep[j]] * (1 + 1e-9)
    while len(keep) > 2 and inside(-1, -2):
        keep.pop()
    while len(keep) > 2 and inside(0, 1):
        keep.pop(0)
    return np.asarray(keep)


def lumen_proxies(sections, *, merge_tol_mm: float | None = None,
                  merge_tol_frac: float | None = None, protect: dict | None = None) -> LumenProxies:
    """One round cone per pair of consecutive cross-sections (optionally merged), mm.

    Parameters
    ----------
    sections : dict[int, BranchSections]
        Branch id -> object with ``s``, ``centers`` (m, 3) mm, ``radii`` (m,) mm.
    merge_tol_mm, merge_tol_frac : float, optional
        Merge tolerance, absolute (mm) and/or relative to the local radius (the smaller applies);
        both None keep every cross-section.
    protect : dict[int, (m,) bool], optional
        Cross-sections that merging must keep (see :func:`junction_sections`).
    """
    _check_sections(sections)
    if merge_tol_mm is not None and not merge_tol_mm > 0:
        raise InputError(f"merge_tol_mm={merge_tol_mm!r}: expected a positive length in mm or None")
    if merge_tol_frac is not None and not merge_tol_frac > 0:
        raise InputError(f"merge_tol_frac={merge_tol_frac!r}: expected a positive fraction or None")
    cols = {k: [] for k in ("p0", "p1", "r0", "r1", "branch", "segment", "s0", "s1", "sec0", "sec1")}
    for bid in sorted(sections):
        sec = sections[bid]
        c = np.asarray(sec.centers, float)
        r = np.asarray(sec.radii, float)
        s = np.asarray(sec.s, float)
        idx = _distinct(c, r, bid=bid)
        pr = None if protect is None or bid not in protect else np.asarray(protect[bid], bool)[idx]
        k = idx[_merge_runs(c[idx], r[idx], merge_tol_mm, merge_tol_frac, pr)]
        a, b = k[:-1], k[1:]
        cols["p0"].append(c[a]); cols["p1"].append(c[b])
        cols["r0"].append(r[a]); cols["r1"].append(r[b])
        cols["s0"].append(s[a]); cols["s1"].append(s[b])
        cols["sec0"].append(a); cols["sec1"].append(b)
        cols["branch"].append(np.full(len(a), bid, np.int64))
        cols["segment"].append(np.arange(len(a), dtype=np.int64))
    arr = {k: np.concatenate(v) for k, v in cols.items()}
    for k in ("branch", "segment", "sec0", "sec1"):
        arr[k] = arr[k].astype(np.int64)
    return LumenProxies(**arr, merge_tol_mm=merge_tol_mm, merge_tol_frac=merge_tol_frac)


def junction_sections(sections, graph, *, radii: float = 4.0) -> dict:
    """Per branch, the cross-sections within ``radii`` local radii (arc length) of an end at a
    node shared with other branches: merging keeps them, so junctions keep their fine rings."""
    deg = graph.degrees()
    out = {}
    for bid, sec in sections.items():
        s = np.asarray(sec.s, float)
        r = np.asarray(sec.radii, float)
        m = np.zeros(len(s), bool)
        b = graph.branches.get(bid)
        if b is not None:
            if deg.get(b.source, 0) >= 2:
                m |= s - s[0] <= radii * r
            if deg.get(b.target, 0) >= 2:
                m |= s[-1] - s <= radii * r
        out[bid] = m
    return out


# --------------------------------------------------------------------------- rings


def lumen_deviation(lumen: LumenProxies, vertices, faces, *, open_ends=None, samples_per_proxy=48):
    """Deviation between the union of lumen proxies and a smooth triangle surface, mm.

    Parameters
    ----------
    lumen : LumenProxies
    vertices : (v, 3) float64, mm
    faces : (t, 3) int
    open_ends : list of ((3,) point, (3,) outward unit normal, radius), optional
        Vessel end planes (inlet, outlets): points from one radius before to two radii beyond
        them, within 1.5 radii of the axis (the caps of a closed surface), are left out: proxies
        end there with half spheres by construction.
    samples_per_proxy : int
        Lateral samples per proxy for the proxy-to-surface direction.

    Returns
    -------
    dict with ``surface_to_lumen_max_mm``, ``surface_to_lumen_rms_mm`` (distance of each surface
    vertex to the proxy union boundary), ``lumen_to_surface_max_mm``, ``lumen_to_surface_rms_mm``
    (distance of proxy-union boundary samples to the surface), ``max_mm`` (the larger of the two
    maxima, a sampled Hausdorff distance) and ``rms_mm``.
    """
    import igl

    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    def beyond(X, ends):
        """Points in an end's cap region: -r < d < 2r along the normal, radial < 1.5 r, hence
        within 2.5 r of the end point (a k-d tree finds those; one pass per end over all points
        took most of the time on a whole brain's hundreds of ends)."""
        from scipy.spatial import cKDTree

        out = np.zeros(len(X), bool)
        if not ends or not len(X):
            return out
        tree = cKDTree(X)
        for p, n, r in ends:
            p, n = np.asarray(p, float), np.asarray(n, float)
            idx = np.asarray(tree.query_ball_point(p, 2.5 * r * (1 + 1e-9)), np.int64)
            if not len(idx):
                continue
            Y = X[idx] - p
            d = Y @ n
            radial = np.linalg.norm(Y - d[:, None] * n, axis=1)
            out[idx[(d > -r) & (d < 2.0 * r) & (radial < 1.5 * r)]] = True
        return out

    ends = [(p, n, r) for p, n, r in (open_ends or [])]
    keep = ~beyond(V, ends)
    Vk = V[keep]
    rmax = float(np.maximum(lumen.r0, lumen.r1).max())
    sd = union_sdf_knn(Vk, lumen.p0, lumen.p1, lumen.r0, lumen.r1)
    d1 = np.abs(sd)
    # proxy union boundary samples: lateral surface points not inside another proxy
    n = len(lumen)
    L = np.linalg.norm(lumen.p1 - lumen.p0, axis=1)
    ok = L > np.abs(lumen.r0 - lumen.r1)
    idx = np.nonzero(ok)[0]
    wax = (lumen.p1[idx] - lumen.p0[idx]) / L[idx, None]
    e1, e2 = _perp_basis(wax)
    sg = (lumen.r0[idx] - lumen.r1[idx]) / L[idx]
    cg = np.sqrt(np.maximum(1 - sg * sg, 0))
    nphi, nax = max(8, samples_per_proxy // 3), 3
    phi = 2 * math.pi * (np.arange(nphi) + 0.5) / nphi
    tt = (np.arange(nax) + 0.5) / nax
    d = np.cos(phi)[None, :, None] * e1[:, None] + np.sin(phi)[None, :, None] * e2[:, None]
    nrm = sg[:, None, None] * wax[:, None] + cg[:, None, None] * d             # (m, nphi, 3)
    pa = lumen.p0[idx][:, None] + lumen.r0[idx][:, None, None] * nrm
    pb = lumen.p1[idx][:, None] + lumen.r1[idx][:, None, None] * nrm
    P = (pa[:, None] + tt[None, :, None, None] * (pb - pa)[:, None]).reshape(-1, 3)
    sdP = union_sdf_knn(P, lumen.p0, lumen.p1, lumen.r0, lumen.r1)
    P = P[sdP >= -1e-6 * rmax]
    P = P[~beyond(P, ends)]
    sq, _, _ = igl.point_mesh_squared_distance(P, V, F) if len(P) else (np.zeros(0), None, None)
    d2 = np.sqrt(sq)
    out = {
        "surface_to_lumen_max_mm": float(d1.max()) if len(d1) else 0.0,
        "surface_to_lumen_rms_mm": float(np.sqrt(np.mean(d1 ** 2))) if len(d1) else 0.0,
        "lumen_to_surface_max_mm": float(d2.max()) if len(d2) else 0.0,
        "lumen_to_surface_rms_mm": float(np.sqrt(np.mean(d2 ** 2))) if len(d2) else 0.0,
        "surface_vertices_used": int(len(Vk)),
        "lumen_samples_used": int(len(P)),
        "proxies": int(n),
    }
    out["max_mm"] = max(out["surface_to_lumen_max_mm"], out["lumen_to_surface_max_mm"])
    out["rms_mm"] = out["surface_to_lumen_rms_mm"]
    return out
