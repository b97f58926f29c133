"""Cross-sections for the proxies: straight from the graph, refined on the surface, densified."""

from __future__ import annotations


import numpy as np

from recon.errors import InputError
from recon.sections import BranchSections

from ._geometry import (rotation_minimizing_frames)
from ._geometry import _perp_basis
from ._proxy_types import _check_sections

def centerline_sections(graph) -> dict[int, BranchSections]:
    """Cross-sections straight from the graph polylines (one per centreline point).

    Tangents are normalised central differences, ups a rotation-minimising frame. Used when no
    surface (with its own sections) is given, and by the tests.
    """
    out = {}
    for bid, b in sorted(graph.branches.items()):
        p = np.asarray(b.points, float)
        d = np.diff(p, axis=0)
        seg = np.linalg.norm(d, axis=1)
        if np.any(seg <= 0):
            raise InputError(f"branch {bid}: consecutive duplicate points (validate the graph first)")
        u = d / seg[:, None]
        t = np.empty_like(p)
        t[0], t[-1] = u[0], u[-1]
        if len(p) > 2:
            mid = u[:-1] + u[1:]
            n = np.linalg.norm(mid, axis=1)
            t[1:-1] = np.where(n[:, None] > 1e-9, mid / np.maximum(n, 1e-300)[:, None], u[1:])
        out[bid] = BranchSections(bid, np.concatenate([[0.0], np.cumsum(seg)]), p.copy(), t,
                            rotation_minimizing_frames(p, t), np.asarray(b.radii, float).copy())
    return out


def _hermite(c0, c1, t0, t1, u):
    """Cubic Hermite points and unit tangents between two sections at parameters ``u`` (k,)."""
    L = float(np.linalg.norm(c1 - c0))
    m0, m1 = t0 * L, t1 * L
    u = u[:, None]
    h00, h10, h01, h11 = 2 * u ** 3 - 3 * u ** 2 + 1, u ** 3 - 2 * u ** 2 + u, -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2
    p = h00 * c0 + h10 * m0 + h01 * c1 + h11 * m1
    d = (6 * u ** 2 - 6 * u) * c0 + (3 * u ** 2 - 4 * u + 1) * m0 + (-6 * u ** 2 + 6 * u) * c1 + (3 * u ** 2 - 2 * u) * m1
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(n > 1e-12, d / np.maximum(n, 1e-300), (c1 - c0) / max(L, 1e-300))
    return p, d


def refine_sections(sections, surface_vertices, *, factor: int = 4, min_bins: int = 6) -> dict[int, BranchSections]:
    """Insert ``factor - 1`` cross-sections between consecutive ones, fitted to the smooth surface.

    Catmull-Clark refines a tube's rings ``2^levels`` times between the base mesh's squares, so
    the final surface bends between the mesher's cross-sections; a round cone per mesher interval
    cannot follow it. Each new section starts on the cubic Hermite curve through the two
    neighbours (centres and tangents), with a linear radius; it is then fitted to the surface
    vertices in its slab (half a sub-interval either side, within twice the radius, and nearer to
    this branch's centreline than to any other): the centre moves to their centroid in the
    section plane and the radius becomes their mean distance from it. Sections whose slab has
    vertices in fewer than ``min_bins`` of 8 angular sectors keep the interpolated values. The
    original sections are kept unchanged; ``ups`` are re-propagated (rotation-minimising) from
    each branch's first up vector.

    Parameters
    ----------
    sections : dict[int, BranchSections], mm
    surface_vertices : (v, 3) float64, mm
    factor : int >= 1 (1 returns copies of the input)
    """
    from scipy.spatial import cKDTree

    _check_sections(sections)
    if not (isinstance(factor, (int, np.integer)) and factor >= 1):
        raise InputError(f"factor={factor!r}: expected an integer >= 1")
    V = np.asarray(surface_vertices, float)
    guess = {}
    for bid in sorted(sections):
        sec = sections[bid]
        c = np.asarray(sec.centers, float)
        t = np.asarray(sec.tangents, float)
        t = t / np.linalg.norm(t, axis=1, keepdims=True)
        r = np.asarray(sec.radii, float)
        s = np.asarray(sec.s, float)
        P, T, R, S, orig = [c[:1]], [t[:1]], [r[:1]], [s[:1]], [True]
        u = np.arange(1, factor) / factor
        for i in range(len(c) - 1):
            if factor > 1:
                p, d = _hermite(c[i], c[i + 1], t[i], t[i + 1], u)
                P.append(p); T.append(d)
                R.append(r[i] + u * (r[i + 1] - r[i])); S.append(s[i] + u * (s[i + 1] - s[i]))
                orig += [False] * (factor - 1)
            P.append(c[i + 1:i + 2]); T.append(t[i + 1:i + 2]); R.append(r[i + 1:i + 2]); S.append(s[i + 1:i + 2])
            orig.append(True)
        guess[bid] = [np.concatenate(P), np.concatenate(T), np.concatenate(R), np.concatenate(S), np.array(orig)]
    out = {}
    if factor > 1 and len(V):
        # vertex -> nearest branch centreline (dense polyline samples)
        allp = np.concatenate([g[0] for g in guess.values()])
        owner = np.concatenate([np.full(len(g[0]), b) for b, g in guess.items()])
        v_owner = owner[cKDTree(allp).query(V)[1]]
        vtree = cKDTree(V)
    for bid, (P, T, R, S, orig) in guess.items():
        P, R = P.copy(), R.copy()
        if factor > 1 and len(V):
            h = np.diff(S)
            hs = np.concatenate([h[:1], np.maximum(h[:-1], h[1:]), h[-1:]]) if len(h) > 1 else np.r_[h, h]
            for j in np.nonzero(~orig)[0]:
                rad = 2.0 * R[j]
                idx = vtree.query_ball_point(P[j], np.hypot(rad, hs[j]))
                if not idx:
                    continue
                idx = np.asarray(idx)
                idx = idx[v_owner[idx] == bid]
                x = V[idx] - P[j]
                ax = x @ T[j]
                keep = np.abs(ax) <= 0.5 * hs[j]
                x = x[keep] - ax[keep, None] * T[j]
                dist = np.linalg.norm(x, axis=1)
                x = x[dist <= rad]
                if len(x) < min_bins:
                    continue
                e1 = _perp_basis(T[j][None])[0][0]
                e2 = np.cross(T[j], e1)
                ang = np.arctan2(x @ e2, x @ e1)
                bins = np.unique(((ang + np.pi) / (2 * np.pi) * 8).astype(int) % 8)
                if len(bins) < min_bins:
                    continue
                cen = x.mean(axis=0)
                P[j] = P[j] + cen
                R[j] = float(np.linalg.norm(x - cen, axis=1).mean())
        # tangents from the fitted centres (central differences), ends and originals kept
        Tn = T.copy()
        if len(P) > 2:
            d = P[2:] - P[:-2]
            n = np.linalg.norm(d, axis=1, keepdims=True)
            Tn[1:-1] = np.where(n > 1e-12, d / np.maximum(n, 1e-300), T[1:-1])
        Tn[orig] = T[orig]
        u0 = np.asarray(sections[bid].ups, float)[0]
        out[bid] = BranchSections(bid, S, P, Tn, rotation_minimizing_frames(P, Tn, u0), R)
    return out


def densify_sections(sections, graph, *, max_spacing_radii: float = 2.0, min_spacing_radii: float = 0.5):
    """Fill long gaps between cross-sections with the graph's own centreline points.

    The mesher leaves joint regions (and branches swallowed by a joint cluster) without tube
    cross-sections, so a branch can have one straight interval tens of radii long where the
    vessel curves. Wherever two consecutive sections are more than ``max_spacing_radii`` times
    the smaller radius apart, the branch polyline's points strictly between them (by arc
    length, at least ``min_spacing_radii`` radii apart) are inserted with their radii; tangents
    of the new sections are central differences and the ups are re-propagated along the branch
    (rotation-minimising, from its first up). Other sections are kept unchanged.
    """
    _check_sections(sections)
    if not max_spacing_radii > 0:
        raise InputError(f"max_spacing_radii={max_spacing_radii!r}: expected a positive number")
    out = {}
    for bid in sorted(sections):
        sec = sections[bid]
        c = np.asarray(sec.centers, float)
        t = np.asarray(sec.tangents, float)
        r = np.asarray(sec.radii, float)
        s = np.asarray(sec.s, float)
        b = graph.branches.get(bid)
        if b is None:
            out[bid] = BranchSections(bid, s.copy(), c.copy(), t.copy(), np.asarray(sec.ups, float).copy(), r.copy())
            continue
        gs = b.arclength()
        gp, gr = np.asarray(b.points, float), np.asarray(b.radii, float)
        P, T, R, S, new = [c[:1]], [t[:1]], [r[:1]], [s[:1]], [False]
        for i in range(len(c) - 1):
            if s[i + 1] - s[i] > max_spacing_radii * min(r[i], r[i + 1]):
                sel = np.nonzero((gs > s[i]) & (gs < s[i + 1]))[0]
                last = s[i]
                for k in sel:
                    step = min_spacing_radii * gr[k]
                    if gs[k] - last >= step and s[i + 1] - gs[k] >= step:
                        P.append(gp[k:k + 1]); T.append(t[i:i + 1]); R.append(gr[k:k + 1]); S.append(gs[k:k + 1])
                        new.append(True)
                        last = gs[k]
            P.append(c[i + 1:i + 2]); T.append(t[i + 1:i + 2]); R.append(r[i + 1:i + 2]); S.append(s[i + 1:i + 2])
            new.append(False)
        P, T, R, S, new = np.concatenate(P), np.concatenate(T), np.concatenate(R), np.concatenate(S), np.array(new)
        if np.any(new):
            for j in np.nonzero(new)[0]:
                d = P[min(j + 1, len(P) - 1)] - P[max(j - 1, 0)]
                T[j] = d / max(np.linalg.norm(d), 1e-300)
            ups = rotation_minimizing_frames(P, T, np.asarray(sec.ups, float)[0])
        else:
            ups = np.asarray(sec.ups, float).copy()
        out[bid] = BranchSections(bid, S, P, T, ups, R)
    return out
