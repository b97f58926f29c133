"""Wall proxies: rings of capsules around each lumen cone, closed at the ends, cut where they
enter another vessel, patched where the wire could slip between them at joints."""

from __future__ import annotations

import math

import numpy as np

from recon.errors import InputError

from ._geometry import (candidate_pairs, min_capsule_clearance, point_segment_distance,
                        round_cone_sdf, union_sdf)
from ._geometry import _perp_basis
from ._proxy_types import DOME_SOURCE, DOME_TARGET, PATCH, RING, LumenProxies, ProxyParams, WallProxies, _check_sections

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
