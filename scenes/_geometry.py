"""Small vectorised geometry kernels shared by the scene builders (all units are the caller's).

Round cones (the convex hull of two spheres) are the lumen proxies of a scene; capsules are
round cones with equal radii. Everything here works on flat arrays of *pairs* (query point,
primitive) so that a neighbour search can feed it without Python loops.
"""

from __future__ import annotations

import numpy as np

__all__ = ["round_cone_sdf", "segment_parameter", "point_segment_distance", "rotation_minimizing_frames",
           "quat_z_to", "candidate_pairs", "union_sdf", "min_capsule_clearance"]


def round_cone_sdf(x, a, b, ra, rb):
    """Signed distance from points to round cones (negative inside).

    Parameters
    ----------
    x, a, b : (n, 3) float64
        Query points and the two sphere centres of each cone (paired row by row).
    ra, rb : (n,) float64
        Sphere radii at ``a`` and ``b``.

    Returns
    -------
    (n,) float64
        Exact outside the cone; inside, the distance to the nearest boundary piece.
    """
    x = np.asarray(x, float)
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    ra = np.asarray(ra, float)
    rb = np.asarray(rb, float)
    ab = b - a
    length = np.linalg.norm(ab, axis=-1)
    safe = np.where(length > 0, length, 1.0)
    w = ab / safe[..., None]
    ax = x - a
    xa = np.einsum("...i,...i->...", ax, w)                      # axial coordinate
    ya = np.linalg.norm(ax - xa[..., None] * w, axis=-1)          # radial coordinate
    s = (ra - rb) / safe
    contained = np.abs(ra - rb) >= length                         # one sphere holds the other
    s = np.clip(s, -1.0, 1.0)
    c = np.sqrt(np.maximum(1.0 - s * s, 0.0))
    q = xa * c - ya * s                                           # coordinate along the generator
    d_a = np.sqrt(xa * xa + ya * ya) - ra
    d_b = np.sqrt((xa - length) ** 2 + ya * ya) - rb
    d_side = xa * s + ya * c - ra
    d = np.where(q < 0, d_a, np.where(q > length * c, d_b, d_side))
    return np.where(contained, np.minimum(d_a, d_b), d)


def segment_parameter(x, a, b):
    """Parameter ``t`` in [0, 1] of the point of segment ``a``-``b`` nearest to ``x`` (broadcast)."""
    ab = b - a
    den = np.einsum("...i,...i->...", ab, ab)
    t = np.einsum("...i,...i->...", x - a, ab) / np.where(den > 0, den, 1.0)
    return np.clip(t, 0.0, 1.0)


def point_segment_distance(x, a, b):
    """Distance from points to segments, ``(n,)``; rows of ``x``, ``a``, ``b`` are paired."""
    t = segment_parameter(x, a, b)
    return np.linalg.norm(x - (a + t[..., None] * (b - a)), axis=-1)


def rotation_minimizing_frames(points, tangents, up0=None):
    """Rotation-minimising ``up`` vectors along a polyline (double reflection, Wang et al. 2008).

    Parameters
    ----------
    points, tangents : (m, 3) float64
        Samples and unit tangents.
    up0 : (3,) float64, optional
        Initial up vector (projected onto the normal plane); any perpendicular if omitted.

    Returns
    -------
    (m, 3) float64 unit vectors, each perpendicular to its tangent.
    """
    p = np.asarray(points, float)
    t = np.asarray(tangents, float)
    m = len(p)
    ups = np.zeros_like(p)
    if up0 is None:
        k = int(np.argmin(np.abs(t[0])))
        up0 = np.zeros(3)
        up0[k] = 1.0
    u = np.asarray(up0, float) - np.dot(up0, t[0]) * t[0]
    if np.linalg.norm(u) < 1e-12:
        k = int(np.argmin(np.abs(t[0])))
        u = np.zeros(3)
        u[k] = 1.0
        u -= np.dot(u, t[0]) * t[0]
    ups[0] = u / np.linalg.norm(u)
    for i in range(m - 1):
        v1 = p[i + 1] - p[i]
        c1 = float(v1 @ v1)
        if c1 < 1e-30:
            ups[i + 1] = ups[i]
            continue
        r_l = ups[i] - (2.0 / c1) * (v1 @ ups[i]) * v1
        t_l = t[i] - (2.0 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - t_l
        c2 = float(v2 @ v2)
        r_n = r_l - (2.0 / c2) * (v2 @ r_l) * v2 if c2 > 1e-30 else r_l
        r_n -= (r_n @ t[i + 1]) * t[i + 1]
        ups[i + 1] = r_n / np.linalg.norm(r_n)
    return ups


def quat_z_to(direction):
    """Unit quaternions ``(w, x, y, z)`` rotating +z onto each row of ``direction`` ((n, 3))."""
    d = np.atleast_2d(np.asarray(direction, float))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    z = np.array([0.0, 0.0, 1.0])
    w = 1.0 + d @ z
    axis = np.cross(np.broadcast_to(z, d.shape), d)
    q = np.concatenate([w[:, None], axis], axis=1)
    flip = w < 1e-12                                  # d == -z: half turn about x
    q[flip] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def candidate_pairs(query_points, query_radius, prim_a, prim_b, prim_reach, *, chunk=20_000):
    """Pairs (query, primitive) whose bounding spheres can touch.

    A query is a ball (``query_points`` (n, 3), ``query_radius`` scalar or (n,)); a primitive is a
    segment ``prim_a``-``prim_b`` ((p, 3)) grown by ``prim_reach`` ((p,)). Primitives are grouped by
    bounding radius (factors of 2) so one long primitive does not widen every search. Returns two
    int64 arrays (query index, primitive index).
    """
    from scipy.spatial import cKDTree

    qp = np.asarray(query_points, float).reshape(-1, 3)
    prim_a = np.asarray(prim_a, float).reshape(-1, 3)
    prim_b = np.asarray(prim_b, float).reshape(-1, 3)
    if len(qp) == 0 or len(prim_a) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    mid = 0.5 * (prim_a + prim_b)
    bound = 0.5 * np.linalg.norm(prim_b - prim_a, axis=1) + np.broadcast_to(np.asarray(prim_reach, float), (len(mid),))
    qr = np.broadcast_to(np.asarray(query_radius, float), (len(qp),))
    level = np.floor(np.log2(np.maximum(bound, 1e-12))).astype(np.int64)
    # queries grouped by radius too, so one search radius (the group's largest) fits every query
    # of a group within a factor of 2; cKDTree.sparse_distance_matrix returns the pairs as arrays
    qlevel = np.floor(np.log2(np.maximum(qr, 1e-12))).astype(np.int64)
    qgroups = [np.nonzero(qlevel == ql)[0] for ql in np.unique(qlevel)]
    out_q, out_p = [], []
    for lv in np.unique(level):
        ids = np.nonzero(level == lv)[0]
        tree = cKDTree(mid[ids])
        bmax = float(bound[ids].max())
        for qids in qgroups:
            for lo in range(0, len(qids), chunk):
                qsel = qids[lo:lo + chunk]
                qtree = cKDTree(qp[qsel])
                pairs = qtree.sparse_distance_matrix(tree, float(qr[qsel].max()) + bmax, output_type="ndarray")
                if not len(pairs):
                    continue
                qi = qsel[pairs["i"].astype(np.int64)]
                pj = ids[pairs["j"].astype(np.int64)]
                keep = pairs["v"] <= qr[qi] + bound[pj]
                out_q.append(qi[keep])
                out_p.append(pj[keep])
    if not out_q:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    qi, pj = np.concatenate(out_q), np.concatenate(out_p)
    order = np.lexsort((pj, qi))       # by query, then primitive
    return qi[order], pj[order]


def union_sdf(points, p0, p1, r0, r1, *, reach, exclude=None, chunk=200_000):
    """Signed distance to a union of round cones, exact where it is at most ``reach`` away.

    Points farther than ``reach`` (scalar or one per point) from every cone get ``+inf`` (the
    caller asked not to care).
    ``exclude(point_index, cone_index) -> bool mask`` drops pairs (e.g. a wall's own branch).
    Returns ``(sdf (n,), nearest cone (n,) or -1)``.
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    out = np.full(len(pts), np.inf)
    arg = np.full(len(pts), -1, np.int64)
    rmax = np.maximum(r0, r1)
    for lo in range(0, len(pts), chunk):
        sl = slice(lo, min(lo + chunk, len(pts)))
        qi, pj = candidate_pairs(pts[sl], reach[sl] if np.ndim(reach) else reach, p0, p1, rmax)
        qi = qi + lo
        if exclude is not None and len(qi):
            keep = ~exclude(qi, pj)
            qi, pj = qi[keep], pj[keep]
        if not len(qi):
            continue
        d = round_cone_sdf(pts[qi], p0[pj], p1[pj], r0[pj], r1[pj])
        order = np.lexsort((d, qi))
        qi_s, d_s, pj_s = qi[order], d[order], pj[order]
        first = np.ones(len(qi_s), bool)
        first[1:] = qi_s[1:] != qi_s[:-1]
        out[qi_s[first]] = d_s[first]
        arg[qi_s[first]] = pj_s[first]
    return out, arg


def min_capsule_clearance(points, a, b, radius, *, reach, chunk=200_000):
    """``min_c(dist(x, axis_c) - radius_c)`` over capsules within ``reach``; ``+inf`` if none."""
    pts = np.asarray(points, float).reshape(-1, 3)
    out = np.full(len(pts), np.inf)
    for lo in range(0, len(pts), chunk):
        sl = slice(lo, min(lo + chunk, len(pts)))
        qi, pj = candidate_pairs(pts[sl], reach, a, b, radius)
        if not len(qi):
            continue
        d = point_segment_distance(pts[sl][qi], a[pj], b[pj]) - radius[pj]
        tmp = np.full(sl.stop - sl.start, np.inf)
        np.minimum.at(tmp, qi, d)
        out[sl] = tmp
    return out


def union_sdf_knn(points, p0, p1, r0, r1, *, k=16, chunk=100_000):
    """Signed distance to a union of round cones, exact: a first answer over the ``k`` cones with
    the nearest axis midpoints, then every cone that holds the point (inside) or whose surface is
    nearer than that answer (outside; the answer bounds the search, so it costs little where the
    first answer is small). The nearest midpoints alone miss a wide cone next to a narrow branch's
    many short cones (an aortic arch and its supra-aortic branches): points inside the wide cone
    were taken as outside the union, points outside it as farther than they are (8.3 mm instead
    of 3.8 mm on a reconstructed MRA aorta)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float).reshape(-1, 3)
    k = int(min(k, len(p0)))
    tree = cKDTree(0.5 * (p0 + p1))
    out = np.empty(len(pts))
    for lo in range(0, len(pts), chunk):
        x = pts[lo:lo + chunk]
        _, j = tree.query(x, k=k)
        j = j.reshape(len(x), k)
        xx = np.repeat(x, k, axis=0)
        jj = j.reshape(-1)
        d = round_cone_sdf(xx, p0[jj], p1[jj], r0[jj], r1[jj]).reshape(len(x), k)
        out[lo:lo + chunk] = d.min(axis=1)
    # every cone within the first answer's distance (zero reach inside: the cones holding it)
    exact, _ = union_sdf(pts, p0, p1, r0, r1, reach=np.maximum(out, 0.0) * (1 + 1e-9) + 1e-12, chunk=50_000)
    np.minimum(out, exact, out=out)
    return out


def _perp_basis(w):
    k = np.argmin(np.abs(w), axis=1)
    e = np.zeros_like(w)
    e[np.arange(len(w)), k] = 1.0
    a = np.cross(w, e)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    return a, np.cross(w, a)
