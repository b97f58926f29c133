"""Collision proxies from the skeleton: lumen round cones and wall capsule rings, in millimetres.

Two kinds of proxy come out of the cross-sections of each branch (``s``, ``centers``,
``tangents``, ``ups``, ``radii``; see :class:`recon.sections` or :func:`centerline_sections`):

* **Lumen proxies** (:func:`lumen_proxies`): one round cone per pair of consecutive
  cross-sections (sphere of radius ``r_i`` at ``c_i`` hulled with the sphere at ``c_{i+1}``;
  equal radii make a capsule), tagged with branch, segment and arc length. Their union
  approximates the lumen; :func:`lumen_deviation` measures it against the smooth surface.
  Optionally, runs of nearly straight, nearly constant-radius sections are merged when every
  dropped cross-section stays within ``merge_tol_mm`` of the merged cone (centre offset plus
  radius error, an upper bound on how far the proxy surface moves there).

* **Wall proxies** (:func:`wall_proxies`): around every lumen segment, a ring of ``K`` capsules
  of radius ``w`` whose axes run at ``r + w`` from the centreline, so each capsule touches the
  lumen from outside at both cross-sections; consecutive segments share their ring points, so
  every ring angle is one continuous chain of capsules. ``K`` is the smallest count that keeps
  the *inner envelope* (how far a point can get past the lumen wall between two neighbouring
  capsules) under ``envelope_frac * r``, and that keeps the axis of the thinnest instrument
  resting in the seam between two capsules within ``instrument_excursion_frac`` of its own
  radius past the lumen wall (in wide vessels a thin wire sinks deeper into the seams than
  ``envelope_frac * r`` says: a 0.014" wire in a 7.6 mm aorta needs 21 capsules, not 14); such a
  ring is closed (neighbours overlap). Where a
  branch ends at a node shared with other branches, a dome of meridian capsules closes it. Then
  every wall capsule is cut (sampled along its axis every ``trim_spacing_frac * w``) wherever it
  reaches more than ``entrance_tol_frac * r_other`` into another branch's lumen: this opens the
  entrances of daughter branches (no wall proxy blocks them) while the pieces that stay tangent
  to both lumens seal the crease between them.

  Gaps: a ring's gap is analytic; at junctions the wall's mid-surface (the points at distance
  ``w`` outside the lumen union, where capsule axes live) is sampled and the largest ball there
  that touches no wall capsule is the gap (its diameter is reported and compared with the
  thinnest instrument the scene declares). Vessel ends of degree 1 (inlet, outlets) stay open.
  Where that ball's clearance (its radius) exceeds ``patch_clearance_frac`` of the instrument's
  radius, *patch spheres* close it (:func:`_patch_gaps`): greedily, at the widest sample, a sphere of the
  sample's distance to the lumen union (so it reaches into no lumen and blocks no entrance),
  until every sample is within the target. At a large vessel's junction with a small one (an
  aortic arch and its supra-aortic branches) the cut parent capsules, fat as the parent, leave
  holes of several mm that the small branch's rings do not cover.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from recon.errors import InputError
from recon.sections import BranchSections

from ._geometry import (candidate_pairs, min_capsule_clearance, point_segment_distance,
                        rotation_minimizing_frames, round_cone_sdf, union_sdf, union_sdf_knn)

__all__ = ["ProxyParams", "LumenProxies", "WallProxies", "centerline_sections",
           "lumen_proxies", "wall_proxies", "lumen_deviation", "ring_metrics", "ring_points",
           "refine_sections", "densify_sections", "junction_sections", "closed_ring_radius",
           "base_wall_radius", "wall_radius"]

# wall capsule kinds (``WallProxies.kind``)
RING, DOME_TARGET, DOME_SOURCE, PATCH = 0, 1, 2, 3


@dataclass(frozen=True)
class ProxyParams:
    """Parameters of the proxy builders (lengths in mm, fractions of the local lumen radius).

    Attributes
    ----------
    refine : int
        Cross-sections per mesher interval after :func:`refine_sections` (1: the mesher's own).
    densify_radii : float or None
        Fill gaps longer than this many radii between cross-sections with the graph's centreline
        points (:func:`densify_sections`; None: off).
    merge_tol_mm, merge_tol_frac : float or None
        Merge runs of lumen segments whose dropped cross-sections stay within this distance of
        the merged cone, absolute and/or as a fraction of the local radius (the smaller applies;
        both None: one proxy per pair of consecutive cross-sections).
    wall_merge_tol_frac : float or None
        The wall rings are built on the lumen segments merged with this relative tolerance
        (fewer, longer rings where the vessel is straight; MuJoCo's loading time grows with the
        square of the geom count). None: one ring per lumen segment.
    wall_radius_frac : float
        Wall capsule radius ``w`` as a fraction of the smaller lumen radius of its segment.
        Fatter capsules need fewer per ring for the same envelope (11 instead of 14 at 1.0
        against 0.5) and have fewer seams, where a wire touches two capsules at once (the vmtk
        aorta at 1.0: 26 % fewer wall capsules, ~30 % fewer contacts, ~12 % faster steps), but
        at 1.0 the BraVa whole brain's junctions open a 0.99 mm gap (> the 0.356 mm wire), so
        0.5 stays the default.
    wall_radius_min_mm : float
        Lower bound on ``w``.
    envelope_frac : float
        Largest inner-envelope error of a ring, as a fraction of the lumen radius; sets the ring
        count (0.1 gives 11 capsules per ring with ``wall_radius_frac`` 1.0, 14 with 0.5).
    instrument_excursion_frac : float
        Largest distance the axis of the thinnest instrument may get past the lumen wall when
        it rests in the seam between two ring capsules, as a fraction of its radius (the harness
        calls a wire whose axis is more than one radius outside the lumen escaped; the rest of the
        radius is left to MuJoCo's soft contacts). Raises the ring count where ``envelope_frac``
        alone would let a thin instrument sink deeper.
    ring_min, ring_max : int
        Bounds on the ring count.
    dome_segments : int
        Capsules per meridian of the dome that closes a branch end at a shared node.
    entrance_tol_frac : float
        A wall capsule may reach at most this fraction of another branch's radius into that
        branch's lumen; deeper parts are cut away.
    trim_spacing_frac : float
        Axis sampling step for the cut, as a fraction of ``w``.
    patch_clearance_frac : float or None
        Junction gaps wider than this fraction of the thinnest instrument's diameter (a sampled
        ball of clearance above ``patch_clearance_frac * radius``) get patch spheres until none is
        (None: no patches; the gap is only measured). Patches are placed with the gap measure
        (``wall_proxies(measure_gaps=True)``, the default) and keep out of the lumen the walls are
        built on (``scenes.build``: the lumen proxies merged by ``wall_merge_tol_frac``, with
        the junctions' sections kept).
    max_patches : int
        Upper bound on the patch spheres of a scene (the report says if the gaps were not all closed).
    """

    refine: int = 1
    densify_radii: float | None = 2.0
    merge_tol_mm: float | None = None
    merge_tol_frac: float | None = None
    wall_merge_tol_frac: float | None = 0.1
    wall_radius_frac: float = 0.5
    wall_radius_min_mm: float = 0.05
    envelope_frac: float = 0.10
    instrument_excursion_frac: float = 0.5
    ring_min: int = 8
    ring_max: int = 48
    dome_segments: int = 4
    entrance_tol_frac: float = 0.05
    trim_spacing_frac: float = 0.5
    patch_clearance_frac: float | None = 0.25
    max_patches: int = 20_000

    def __post_init__(self):
        if not (isinstance(self.refine, int) and self.refine >= 1):
            raise InputError(f"refine={self.refine!r}: expected an integer >= 1")
        if self.merge_tol_frac is not None and not self.merge_tol_frac > 0:
            raise InputError(f"merge_tol_frac={self.merge_tol_frac!r}: expected a positive fraction or None")
        if self.wall_merge_tol_frac is not None and not self.wall_merge_tol_frac > 0:
            raise InputError(f"wall_merge_tol_frac={self.wall_merge_tol_frac!r}: expected a positive fraction or None")
        if self.merge_tol_mm is not None and not self.merge_tol_mm > 0:
            raise InputError(f"merge_tol_mm={self.merge_tol_mm!r}: expected a positive length in mm or None")
        for name in ("wall_radius_frac", "envelope_frac", "instrument_excursion_frac", "trim_spacing_frac"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name}={v!r}: expected a positive number")
        if not 3 <= self.ring_min <= self.ring_max:
            raise InputError(f"ring_min={self.ring_min}, ring_max={self.ring_max}: expected 3 <= ring_min <= ring_max")
        if self.dome_segments < 1:
            raise InputError(f"dome_segments={self.dome_segments}: expected >= 1")
        if not self.entrance_tol_frac >= 0:
            raise InputError(f"entrance_tol_frac={self.entrance_tol_frac!r}: expected >= 0")
        if self.patch_clearance_frac is not None and not (np.isfinite(self.patch_clearance_frac)
                                                          and 0 < self.patch_clearance_frac <= 1):
            raise InputError(f"patch_clearance_frac={self.patch_clearance_frac!r}: expected a fraction in (0, 1] or None")
        if not (isinstance(self.max_patches, int) and self.max_patches >= 0):
            raise InputError(f"max_patches={self.max_patches!r}: expected an integer >= 0")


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


@dataclass
class LumenProxies:
    """Round-cone lumen proxies, mm (row j is one proxy).

    Attributes
    ----------
    p0, p1 : (n, 3) float64     sphere centres (upstream, downstream)
    r0, r1 : (n,) float64       sphere radii
    branch, segment : (n,) int64
        Branch id and the segment's index within its branch (0 at the source).
    s0, s1 : (n,) float64       arc length of the two ends along the branch
    sec0, sec1 : (n,) int64     indices of the two cross-sections in the branch's sections
    merge_tol_mm : float or None
    """

    p0: np.ndarray
    p1: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    branch: np.ndarray
    segment: np.ndarray
    s0: np.ndarray
    s1: np.ndarray
    sec0: np.ndarray
    sec1: np.ndarray
    merge_tol_mm: float | None = None
    merge_tol_frac: float | None = None

    def __len__(self) -> int:
        return len(self.p0)

    def arrays(self) -> dict[str, np.ndarray]:
        """The ``lumen_*`` arrays of ``vessel.npz`` (see docs/HELPERS.md)."""
        return {"lumen_p0": self.p0, "lumen_p1": self.p1, "lumen_r0": self.r0, "lumen_r1": self.r1,
                "lumen_branch": self.branch, "lumen_segment": self.segment,
                "lumen_s0": self.s0, "lumen_s1": self.s1}

    def sdf(self, points, *, reach):
        """Signed distance to the union of the proxies (``+inf`` beyond ``reach``), mm."""
        return union_sdf(points, self.p0, self.p1, self.r0, self.r1, reach=reach)[0]


def _check_sections(sections) -> None:
    if not sections:
        raise InputError("sections: expected at least one branch, got none")
    for bid, sec in sections.items():
        c = np.asarray(sec.centers)
        r = np.asarray(sec.radii)
        if c.ndim != 2 or c.shape[1] != 3 or len(c) < 2:
            raise InputError(f"sections[{bid}].centers: expected shape (m>=2, 3), got {c.shape}")
        if r.shape != (len(c),) or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise InputError(f"sections[{bid}].radii: expected {len(c)} positive finite radii")
        if not np.all(np.isfinite(c)):
            raise InputError(f"sections[{bid}].centers: NaN or Inf")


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
def ring_metrics(r, w, K, probe_radius=0.0):
    """Analytic quantities of a ring of ``K`` capsules of radius ``w`` around a lumen of radius ``r``.

    The capsule axes lie on the circle ``R = r + w``. Returns ``(gap, envelope, envelope_probe)``
    in the units of ``r``:

    * ``gap``: diameter of the largest ball centred on the axis circle between two neighbours
      that touches neither (<= 0: the ring is closed); it bounds the real slot width from above;
    * ``envelope``: how far past the lumen wall a point can get between two neighbours
      (``inf`` when the ring is open);
    * ``envelope_probe``: the same for the surface of a probe of radius ``probe_radius``.
    """
    r = np.asarray(r, float)
    w = np.asarray(w, float)
    R = r + w
    al = math.pi / K
    gap = 2.0 * (2.0 * R * math.sin(al / 2) - w)
    h2 = w * w - (R * math.sin(al)) ** 2
    env = np.where(h2 >= 0, R * math.cos(al) - np.sqrt(np.maximum(h2, 0)) - r, np.inf)
    a = probe_radius
    h2a = (w + a) ** 2 - (R * math.sin(al)) ** 2
    env_a = np.where(h2a >= 0, R * math.cos(al) - np.sqrt(np.maximum(h2a, 0)) + a - r, np.inf)
    return gap, env, env_a


def ring_points(sections, i, w, K):
    """The ``K`` wall-ring axis points at cross-section ``i`` for wall radius ``w``, (K, 3) mm."""
    c = np.asarray(sections.centers, float)[i]
    t = np.asarray(sections.tangents, float)[i]
    t = t / np.linalg.norm(t)
    u = np.asarray(sections.ups, float)[i]
    u = u - np.dot(u, t) * t
    u /= np.linalg.norm(u)
    v = np.cross(t, u)
    th = 2.0 * math.pi * np.arange(K) / K
    d = np.cos(th)[:, None] * u + np.sin(th)[:, None] * v
    return c + (float(np.asarray(sections.radii)[i]) + w) * d


def _ring_count(r, w, params, probe=0.0):
    """Smallest K whose inner envelope is within ``envelope_frac * r`` for every (r, w) and keeps
    the axis of an instrument of radius ``probe`` within ``instrument_excursion_frac * probe``
    past the lumen wall (``envelope_probe - probe``)."""
    for K in range(params.ring_min, params.ring_max + 1):
        _, env, env_a = ring_metrics(r, w, K, probe)
        if (np.all(env <= params.envelope_frac * r + 1e-12)
                and np.all(env_a - probe <= params.instrument_excursion_frac * probe + 1e-12)):
            return K
    return params.ring_max


@dataclass
class WallProxies:
    """Wall capsules, mm (row j is one capsule; ``p0 == p1`` is a sphere).

    Attributes
    ----------
    p0, p1 : (n, 3) float64
    radius : (n,) float64
    branch : (n,) int64
    segment : (n,) int64        index of the cross-section where the capsule's lumen segment starts
                                (= the lumen segment index when no section was merged or dropped;
                                the end segment for domes)
    ring : (n,) int64           angular index within the ring
    piece : (n,) int64          index of the piece after cutting (0 if uncut)
    kind : (n,) int64           0 ring, 1 dome at the branch target, 2 dome at the branch source,
                                3 patch sphere closing a junction gap (``p0 == p1``)
    level : (n,) int64          meridian step for domes, 0 for rings
    ring_count : dict[int, int] branch id -> K
    report : dict               counts, gaps, envelope errors (see :func:`wall_proxies`)
    """

    p0: np.ndarray
    p1: np.ndarray
    radius: np.ndarray
    branch: np.ndarray
    segment: np.ndarray
    ring: np.ndarray
    piece: np.ndarray
    kind: np.ndarray
    level: np.ndarray
    ring_count: dict = field(default_factory=dict)
    report: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.p0)


def _unit_perp(t, u):
    v = np.cross(t, u)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def base_wall_radius(ra, rb, params: ProxyParams):
    """Wall capsule radius (mm) of a segment with end radii ``ra``, ``rb`` before its ring is
    closed: ``wall_radius_frac`` of the narrower end, at least ``wall_radius_min_mm``."""
    return np.maximum(params.wall_radius_frac * np.minimum(ra, rb), params.wall_radius_min_mm)


def wall_radius(ra, rb, K: int, params: ProxyParams):
    """Wall capsule radius (mm) of a segment's ring of ``K`` capsules (:func:`base_wall_radius`,
    fattened where the ring would stay open at the wider end: :func:`closed_ring_radius`)."""
    return closed_ring_radius(base_wall_radius(ra, rb, params), np.maximum(ra, rb), K)


def closed_ring_radius(w, r, K: int):
    """Capsule radius (mm) at least ``w`` with which a ring of ``K`` capsules around a lumen of
    radius ``r`` closes, 2 (r + w) sin(pi / 2K) <= w (``w`` unchanged where it already does,
    and for K < 4, whose rings no capsule radius closes this way)."""
    if K < 4:                          # 2 sin(pi / 2K) >= 1 (and rounds to just below it at K = 3)
        return w
    sa = math.sin(0.5 * math.pi / K)
    return np.maximum(w, 2.0 * sa * np.asarray(r, float) / (1.0 - 2.0 * sa))


def wall_proxies(sections, graph, lumen: LumenProxies, *, thinnest_instrument_mm: float,
                 params: ProxyParams = ProxyParams(), measure_gaps: bool = True) -> WallProxies:
    """Capsule rings around the lumen proxies, opened where other branches leave, mm.

    Parameters
    ----------
    sections : dict[int, BranchSections]
        The sections ``lumen`` was built from (``ups`` give the ring frames).
    graph : recon.graph.VascularGraph
        Gives the node degrees: branch ends at nodes of degree >= 2 get a dome.
    lumen : LumenProxies
    thinnest_instrument_mm : float
        Outer diameter of the thinnest instrument the scene declares; the report says whether
        every gap is smaller.
    params : ProxyParams
    measure_gaps : bool
        Sample the junctions to measure their gaps (the expensive part of the report).

    Returns
    -------
    WallProxies with ``report`` keys ``count``, ``count_before_cut``, ``ring_count`` (min/max),
    ``ring_gap_max_mm`` (analytic, <= 0 closed), ``junction_gap_max_mm`` (sampled),
    ``gap_max_mm``, ``gap_below_instrument`` (bool), ``envelope_error_max_mm``,
    ``envelope_error_instrument_mm``, ``instrument_axis_excursion_max_mm`` (how far the
    thinnest instrument's axis can get past the lumen wall in a ring seam), ``entrance_intrusion_max_mm``, ``entrance_tol_max_mm``,
    ``own_intrusion_max_mm``.
    """
    if not (np.isfinite(thinnest_instrument_mm) and thinnest_instrument_mm > 0):
        raise InputError(f"thinnest_instrument_mm={thinnest_instrument_mm!r}: expected a positive diameter in mm")
    _check_sections(sections)
    deg = graph.degrees()
    probe = 0.5 * thinnest_instrument_mm
    cols = {k: [] for k in ("p0", "p1", "radius", "branch", "segment", "ring", "kind", "level",
                            "s0", "s1")}
    ring_count = {}
    ring_stats = []  # (gap, env, env_probe) per segment end
    end_caps = []    # (branch, J, r, w, kind) for gap sampling
    open_ends = []   # (centre, outward tangent, reach mm) of every branch end at a node of degree 1

    def add(p0, p1, w, bid, seg, ring, kind, level, s0, s1):
        n = len(p0)
        cols["p0"].append(p0); cols["p1"].append(p1)
        cols["radius"].append(np.broadcast_to(w, (n,)).astype(float))
        for key, val in (("branch", bid), ("segment", seg), ("ring", ring), ("kind", kind), ("level", level)):
            cols[key].append(np.broadcast_to(np.asarray(val, np.int64), (n,)).copy())
        cols["s0"].append(np.broadcast_to(s0, (n,)).astype(float))
        cols["s1"].append(np.broadcast_to(s1, (n,)).astype(float))

    for bid in sorted(sections):
        sec = sections[bid]
        sel = lumen.branch == bid
        if not np.any(sel):
            continue
        c = np.asarray(sec.centers, float)
        t = np.asarray(sec.tangents, float)
        t = t / np.linalg.norm(t, axis=1, keepdims=True)
        u = np.asarray(sec.ups, float)
        u = u - np.einsum("ij,ij->i", u, t)[:, None] * t
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = _unit_perp(t, u)
        r = np.asarray(sec.radii, float)
        ia, ib = lumen.sec0[sel], lumen.sec1[sel]
        segs = lumen.sec0[sel]          # provenance: cross-section index where the run starts
        s0, s1 = lumen.s0[sel], lumen.s1[sel]
        w = base_wall_radius(r[ia], r[ib], params)
        K = _ring_count(np.concatenate([r[ia], r[ib]]), np.concatenate([w, w]), params, probe)
        ring_count[bid] = K
        # w follows a segment's narrower end: where its ends differ several-fold in radius (an SWC
        # side branch starts at its parent's sample, with the parent's radius: 12 mm to 1 mm in
        # one step off an aorta), even ring_max capsules leave the ring open at the wide end;
        # such a segment's capsules are fattened until its ring closes (2 (r + w) sin(pi / 2K) <= w)
        w = wall_radius(r[ia], r[ib], K, params)
        th = 2.0 * math.pi * np.arange(K) / K
        cos, sin = np.cos(th), np.sin(th)
        for rr in (r[ia], r[ib]):
            ring_stats.append(ring_metrics(rr, w, K, probe))
        # ring points (n_seg, K, 3) at both ends of every segment
        da = cos[None, :, None] * u[ia][:, None, :] + sin[None, :, None] * v[ia][:, None, :]
        db = cos[None, :, None] * u[ib][:, None, :] + sin[None, :, None] * v[ib][:, None, :]
        pa = c[ia][:, None, :] + (r[ia] + w)[:, None, None] * da
        pb = c[ib][:, None, :] + (r[ib] + w)[:, None, None] * db
        nseg = len(ia)
        add(pa.reshape(-1, 3), pb.reshape(-1, 3), np.repeat(w, K), bid, np.repeat(segs, K),
            np.tile(np.arange(K), nseg), RING, 0, np.repeat(s0, K), np.repeat(s1, K))
        # domes at ends shared with other branches
        b = graph.branches.get(bid)
        if b is not None and deg.get(b.target, 0) == 1:
            open_ends.append((c[ib[-1]], t[ib[-1]], 2.0 * (r[ib[-1]] + w[-1])))
        if b is not None and deg.get(b.source, 0) == 1:
            open_ends.append((c[ia[0]], -t[ia[0]], 2.0 * (r[ia[0]] + w[0])))
        ends = []
        if b is not None and deg.get(b.target, 0) >= 2:
            ends.append((DOME_TARGET, ib[-1], t[ib[-1]], u[ib[-1]], w[-1], segs[-1], s1[-1]))
        if b is not None and deg.get(b.source, 0) >= 2:
            ends.append((DOME_SOURCE, ia[0], -t[ia[0]], u[ia[0]], w[0], segs[0], s0[0]))
        m = params.dome_segments
        dpsi = 0.5 * math.pi / m
        for kind, i, axis, up, wd, seg, s_end in ends:
            J, R = c[i], r[i] + wd
            Rc = R / math.cos(dpsi / 2)
            side = _unit_perp(axis[None], up[None])[0]
            psi = dpsi * np.arange(m + 1)
            dk = cos[:, None] * up[None, :] + sin[:, None] * side[None, :]       # (K, 3)
            verts = J + Rc * (np.cos(psi)[None, :, None] * dk[:, None, :]
                              + np.sin(psi)[None, :, None] * axis[None, None, :])  # (K, m+1, 3)
            add(verts[:, :-1].reshape(-1, 3), verts[:, 1:].reshape(-1, 3), wd, bid, seg,
                np.repeat(np.arange(K), m), kind, np.tile(np.arange(m), K), s_end, s_end)
            end_caps.append((bid, J, r[i], wd, K))

    arr = {k: np.concatenate(v) for k, v in cols.items()}
    n_before = len(arr["p0"])
    pieces, cut_report = _cut_at_other_lumens(arr, lumen, params)
    report = {
        "count_before_cut": int(n_before),
        "count": int(len(pieces["p0"])),
        "ring_count_min": int(min(ring_count.values())),
        "ring_count_max": int(max(ring_count.values())),
        "thinnest_instrument_mm": float(thinnest_instrument_mm),
    }
    gaps = np.concatenate([g[0] for g in ring_stats])
    env = np.concatenate([g[1] for g in ring_stats])
    env_a = np.concatenate([g[2] for g in ring_stats])
    report["ring_gap_max_mm"] = float(gaps.max())
    report["envelope_error_max_mm"] = float(env.max())
    report["envelope_error_instrument_mm"] = float(env_a.max())
    report["instrument_axis_excursion_max_mm"] = float(env_a.max() - probe)
    report.update(cut_report)
    wp = WallProxies(pieces["p0"], pieces["p1"], pieces["radius"], pieces["branch"], pieces["segment"],
                     pieces["ring"], pieces["piece"], pieces["kind"], pieces["level"], ring_count, report)
    if measure_gaps:
        q, wq, bq, sq = _junction_samples(wp, lumen, pieces["cut_segments"], end_caps, open_ends)
        clear = _wall_clearance(q, wp, probe)
        if params.patch_clearance_frac is not None:
            target = params.patch_clearance_frac * probe
            c, rs, pb, clear, left = _patch_gaps(q, sq, bq, wq, clear, target, params.max_patches)
            if len(c):
                wp = _with_patches(wp, c, rs, pb, lumen)
                report["count"] = int(len(wp))
            report["patch_spheres"] = int(len(c))
            report["patch_target_clearance_mm"] = float(target)
            report["patch_gaps_left"] = int(left)
        jg = _gap_report(q, bq, clear, probe)
        report.update(jg)
        report["gap_max_mm"] = float(max(0.0, report["ring_gap_max_mm"], jg["junction_gap_max_mm"]))
        report["gap_below_instrument"] = bool(report["gap_max_mm"] < thinnest_instrument_mm)
    return wp


def _cut_at_other_lumens(arr, lumen: LumenProxies, params: ProxyParams, *, chunk=20_000):
    """Cut wall capsules where they reach too deep into another branch's lumen."""
    p0, p1, w = arr["p0"], arr["p1"], arr["radius"]
    L = np.linalg.norm(p1 - p0, axis=1)
    h = params.trim_spacing_frac * w
    ns = np.maximum(np.ceil(L / h).astype(np.int64), 1) + 1          # samples per capsule
    start = np.concatenate([[0], np.cumsum(ns)[:-1]])
    total = int(ns.sum())
    cap_of = np.repeat(np.arange(len(p0)), ns)
    tpar = (np.arange(total) - start[cap_of]) / (ns[cap_of] - 1)
    xs = p0[cap_of] + tpar[:, None] * (p1 - p0)[cap_of]
    s_at = arr["s0"][cap_of] + tpar * (arr["s1"] - arr["s0"])[cap_of]
    bad = np.zeros(total, bool)
    ent_max, own_max, tol_max = 0.0, 0.0, 0.0
    rmax = np.maximum(lumen.r0, lumen.r1)
    kept_pairs = []
    for lo in range(0, len(p0), chunk):
        caps = np.arange(lo, min(lo + chunk, len(p0)))
        # pairs (capsule, lumen proxy) that can touch, then expanded to the capsule's samples
        ci, lj = candidate_pairs(0.5 * (p0[caps] + p1[caps]), 0.5 * L[caps] + w[caps], lumen.p0, lumen.p1, rmax)
        ci = caps[ci]
        cnt = ns[ci]
        pair_of = np.repeat(np.arange(len(ci)), cnt)
        first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        samp = start[ci][pair_of] + (np.arange(int(cnt.sum())) - first[pair_of])
        lj_s = lj[pair_of]
        wc = w[cap_of[samp]]
        R_local = lumen.r0[lj_s] + wc
        # same-branch proxies near the capsule along the branch are its own lumen, not an entrance
        own = (lumen.branch[lj_s] == arr["branch"][cap_of[samp]]) & (
            (s_at[samp] >= lumen.s0[lj_s] - 2 * R_local) & (s_at[samp] <= lumen.s1[lj_s] + 2 * R_local))
        d = round_cone_sdf(xs[samp], lumen.p0[lj_s], lumen.p1[lj_s], lumen.r0[lj_s], lumen.r1[lj_s])
        pen = wc - d
        tol = params.entrance_tol_frac * np.minimum(lumen.r0[lj_s], lumen.r1[lj_s])
        bad[samp[(~own) & (pen > tol)]] = True
        if np.any(~own):
            tol_max = max(tol_max, float(tol[~own].max()))
        kept_pairs.append((samp, own, pen))
    for samp, own, pen in kept_pairs:
        kept = ~bad[samp]
        e = pen[(~own) & kept]
        o = pen[own & kept]
        if len(e):
            ent_max = max(ent_max, float(e.max()))
        if len(o):
            own_max = max(own_max, float(o.max()))
    # pieces: maximal runs of good samples within each capsule
    good = ~bad
    idx = np.arange(total)
    newrun = good & ~np.concatenate([[False], good[:-1] & (cap_of[1:] == cap_of[:-1])])
    endrun = good & ~np.concatenate([good[1:] & (cap_of[1:] == cap_of[:-1]), [False]])
    a_idx, b_idx = idx[newrun], idx[endrun]
    caps = cap_of[a_idx]
    piece = np.zeros(len(a_idx), np.int64)
    if len(a_idx):
        change = np.concatenate([[True], caps[1:] != caps[:-1]])
        grp = np.cumsum(change) - 1
        firsts = np.nonzero(change)[0]
        piece = np.arange(len(a_idx)) - firsts[grp]
    out = {"p0": xs[a_idx], "p1": xs[b_idx], "radius": w[caps], "piece": piece}
    for k in ("branch", "segment", "ring", "kind", "level"):
        out[k] = arr[k][caps]
    was_cut = np.zeros(len(p0), bool)
    was_cut[cap_of[bad]] = True
    out["cut_segments"] = set(zip(arr["branch"][was_cut].tolist(), arr["segment"][was_cut].tolist()))
    rep = {
        "cut_capsules": int(was_cut.sum()),
        "removed_capsules": int(len(p0) - len(np.unique(caps))),
        "entrance_intrusion_max_mm": max(ent_max, 0.0),
        "entrance_tol_max_mm": tol_max,
        "own_intrusion_max_mm": max(own_max, 0.0),
    }
    return out, rep


def _fibonacci_sphere(n):
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = math.pi * (1 + 5 ** 0.5) * k
    rho = np.sqrt(1 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


def _perp_basis(w):
    k = np.argmin(np.abs(w), axis=1)
    e = np.zeros_like(w)
    e[np.arange(len(w)), k] = 1.0
    a = np.cross(w, e)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    return a, np.cross(w, a)


def _junction_samples(walls: WallProxies, lumen: LumenProxies, cut_segments, end_caps, open_ends=()):
    """Samples of the wall's mid-surface near junctions (see module doc): ``(q (m, 3), w (m,),
    branch (m,), distance to the lumen union (m,))``.

    Samples past the end plane of an open vessel end and within ``reach`` of its centre
    (``open_ends``: (centre, outward tangent, reach) of the end cross-section, whose plane is the
    plane of its wall ring; reach twice the ring's outer radius) are in the vessel's own opening, not a gap
    in its wall: the lumen's round-cone cap and its sides reach past a ring plane tilted against
    the segment axis, and were once reported as a 1.96 mm gap on a demo phantom."""
    w_of = {}
    for b, s, w in zip(walls.branch.tolist(), walls.segment.tolist(), walls.radius.tolist()):
        w_of[(b, s)] = max(w, w_of.get((b, s), 0.0))
    # cut segments and their neighbours along the branch (walls.segment and cut_segments name a
    # segment by its start cross-section, lumen.sec0; neighbours are the next rows of ``lumen``)
    row_of = {(int(b), int(k)): j for j, (b, k) in enumerate(zip(lumen.branch, lumen.sec0))}
    near_rows = set()
    for key in cut_segments:
        j = row_of.get((int(key[0]), int(key[1])))
        if j is None:
            continue
        for jj in (j - 1, j, j + 1):
            if 0 <= jj < len(lumen) and lumen.branch[jj] == key[0]:
                near_rows.add(jj)
    qs, ws, where = [], [], []
    for j in sorted(near_rows):
        key = (int(lumen.branch[j]), int(lumen.sec0[j]))
        wj = w_of.get(key)
        if wj is None:
            wj = 0.5 * min(lumen.r0[j], lumen.r1[j])
        K = walls.ring_count.get(key[0], 16)
        a, b = lumen.p0[j], lumen.p1[j]
        ra, rb = lumen.r0[j], lumen.r1[j]
        L = float(np.linalg.norm(b - a))
        if L <= abs(ra - rb):
            continue
        wax = (b - a) / L
        e1, e2 = _perp_basis(wax[None])
        sg = (ra - rb) / L
        cg = math.sqrt(max(1 - sg * sg, 0))
        nphi = 4 * K
        nax = max(2, int(math.ceil(L / (0.5 * wj))) + 1)
        phi = 2 * math.pi * (np.arange(nphi) + 0.5) / nphi
        d = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
        n = sg * wax[None] + cg * d                                   # outward normals
        tt = np.linspace(0, 1, nax)
        pa = a + ra * n
        pb = b + rb * n
        p = pa[None] + tt[:, None, None] * (pb - pa)[None]
        q = (p + wj * n[None]).reshape(-1, 3)
        qs.append(q); ws.append(np.full(len(q), wj)); where.append(np.full(len(q), key[0]))
    for bid, J, r, w, K in end_caps:
        dirs = _fibonacci_sphere(max(64, 8 * K * K // 4))
        q = J + (r + w) * dirs
        qs.append(q); ws.append(np.full(len(q), w)); where.append(np.full(len(q), bid))
    if not qs:
        z = np.zeros(0)
        return np.zeros((0, 3)), z, np.zeros(0, np.int64), z
    q = np.concatenate(qs)
    wq = np.concatenate(ws)
    bq = np.concatenate(where)
    # exact within reach (the nearest cones by axis midpoint miss a wide vessel's cone next to a
    # small branch's many short ones: points near or inside the wide lumen were taken for wall)
    sd = union_sdf(q, lumen.p0, lumen.p1, lumen.r0, lumen.r1, reach=2.0 * wq, chunk=50_000)[0]
    on_mid = sd >= wq * (1 - 0.02)
    for c_end, t_end, reach_end in open_ends:
        dq = q - c_end
        on_mid &= ~((dq @ t_end > 0.0) & (np.einsum("ij,ij->i", dq, dq) <= reach_end * reach_end))
    return q[on_mid], wq[on_mid], bq[on_mid], sd[on_mid]


def _junction_gaps(walls: WallProxies, lumen: LumenProxies, cut_segments, end_caps, probe, open_ends=()) -> dict:
    """Largest wall gap near junctions (:func:`_junction_samples`, then :func:`_gap_report`)."""
    q, _, bq, _ = _junction_samples(walls, lumen, cut_segments, end_caps, open_ends)
    return _gap_report(q, bq, _wall_clearance(q, walls, probe), probe)


def _wall_clearance(q, walls: WallProxies, probe):
    """Clearance of each sample from the wall capsules, looked at within ``2 * probe`` (a wider
    clearance is a gap the instrument passes: no need to look further)."""
    return min_capsule_clearance(q, walls.p0, walls.p1, walls.radius, reach=2.0 * probe, chunk=20_000)


def _gap_report(q, bq, clear, probe) -> dict:
    """The largest gap (twice the largest clearance of a sample, ``clear`` from
    :func:`min_capsule_clearance` within ``2 * probe``) and where it is."""
    gap = 2.0 * np.maximum(clear, 0.0)
    reach = 2.0 * probe
    out = {"junction_gap_samples": int(len(q))}
    if len(q) == 0:
        out["junction_gap_max_mm"] = 0.0
        return out
    i = int(np.argmax(gap))
    # no wall within reach: the gap is at least 2 * reach (twice the instrument diameter)
    out["junction_gap_max_mm"] = float(gap[i]) if np.isfinite(gap[i]) else float(2 * reach)
    out["junction_gap_open"] = bool(not np.isfinite(gap[i]))
    out["junction_gap_count"] = int(np.sum(gap >= 2 * probe))
    out["junction_gap_at_mm"] = [round(float(x), 4) for x in q[i]]
    out["junction_gap_branch"] = int(bq[i])
    return out


def _patch_gaps(q, sd, bq, wq, clear, target, max_patches):
    """Greedy cover of the mid-surface samples whose clearance exceeds ``target``: a sphere at the
    widest one, of its distance to the lumen union less 2 % of ``w`` (no lumen is entered), until
    every sample is within ``target`` or ``max_patches`` spheres were placed (each sample is tried
    once; one too close to the lumen to hold a sphere wider than ``target`` is left as it is).

    Returns ``(centres (k, 3), radii (k,), branch (k,), clearance after (m,), samples left above target)``."""
    from scipy.spatial import cKDTree

    clear = np.array(clear, float)
    idx = np.flatnonzero(clear > target)
    cs, rs, bs = [], [], []
    if len(idx):
        Q, C = q[idx], clear[idx]
        R = np.maximum(np.where(np.isfinite(sd[idx]), sd[idx], 0.0) - 0.02 * wq[idx], 0.0)
        tree = cKDTree(Q)
        tried = np.zeros(len(idx), bool)
        while len(cs) < max_patches:
            live = np.flatnonzero((C > target) & ~tried)
            if not len(live):
                break
            i = live[np.argmax(C[live])]
            tried[i] = True
            if R[i] <= target:
                continue
            cs.append(Q[i]); rs.append(R[i]); bs.append(bq[idx[i]])
            # only samples within the sphere's reach change (clearance <= its distance - R)
            near = np.asarray(tree.query_ball_point(Q[i], R[i] + max(target, float(np.max(np.where(
                np.isfinite(C[live]), C[live], 0.0))))), np.int64)
            if len(near):
                np.minimum.at(C, near, np.linalg.norm(Q[near] - Q[i], axis=1) - R[i])
        clear[idx] = C
    left = int(np.count_nonzero(clear > target))
    return (np.asarray(cs, float).reshape(-1, 3), np.asarray(rs, float), np.asarray(bs, np.int64), clear, left)


def _with_patches(wp: WallProxies, c, rs, pb, lumen: LumenProxies) -> WallProxies:
    """``wp`` with patch spheres appended (kind PATCH; segment: the nearest lumen proxy of the
    sphere's branch, by the sample's branch)."""
    seg = np.zeros(len(c), np.int64)
    for k, (x, b) in enumerate(zip(c, pb)):
        sel = np.flatnonzero(lumen.branch == b)
        if len(sel):
            d = point_segment_distance(np.repeat(x[None], len(sel), axis=0), lumen.p0[sel], lumen.p1[sel])
            seg[k] = int(lumen.sec0[sel[int(np.argmin(d))]])
    n = len(c)
    return WallProxies(np.concatenate([wp.p0, c]), np.concatenate([wp.p1, c]), np.concatenate([wp.radius, rs]),
                       np.concatenate([wp.branch, pb]), np.concatenate([wp.segment, seg]),
                       np.concatenate([wp.ring, np.arange(n, dtype=np.int64)]),
                       np.concatenate([wp.piece, np.zeros(n, np.int64)]),
                       np.concatenate([wp.kind, np.full(n, PATCH, np.int64)]),
                       np.concatenate([wp.level, np.zeros(n, np.int64)]), wp.ring_count, wp.report)


# --------------------------------------------------------------------------- deviation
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
