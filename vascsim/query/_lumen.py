"""The geometry a query is built from, on the host (NumPy): round cones of a graph or of the
mesher's cross-sections, the triangulated surface, the wall samples, the cold-start seed grid
and the surface's pseudo-normals."""

from __future__ import annotations

import numpy as np

from recon.errors import InputError

from ._types import _LUMEN_KEYS

# ----------------------------------------------------------------------------- inputs
def _as_array(name, value, *, dtype, shape_tail=(), allow_none=False):
    if value is None:
        if allow_none:
            return None
        raise InputError(f"{name}: missing, expected an array")
    try:
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: cannot be read as {np.dtype(dtype).name} ({e})") from None
    if a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != tuple(shape_tail):
        want = "(n" + "".join(f", {s}" for s in shape_tail) + ")"
        raise InputError(f"{name}: shape {a.shape}, expected {want}")
    return a


def lumen_from_graph(graph) -> dict:
    """Lumen round cones of a :class:`recon.graph.VascularGraph`, one per pair of
    consecutive centerline samples, as the ``lumen_*`` arrays of ``vessel.npz`` (mm).
    Zero-length segments (duplicate samples) are dropped."""
    cols = {k: [] for k in _LUMEN_KEYS}
    for bid in sorted(graph.branches):
        b = graph.branches[bid]
        pts = np.asarray(b.points, float)
        rad = np.asarray(b.radii, float)
        s = b.arclength()
        k = 0
        for i in range(len(pts) - 1):
            if np.linalg.norm(pts[i + 1] - pts[i]) <= 0.0:
                continue
            cols["lumen_p0"].append(pts[i])
            cols["lumen_p1"].append(pts[i + 1])
            cols["lumen_r0"].append(rad[i])
            cols["lumen_r1"].append(rad[i + 1])
            cols["lumen_branch"].append(bid)
            cols["lumen_segment"].append(k)
            cols["lumen_s0"].append(s[i])
            cols["lumen_s1"].append(s[i + 1])
            k += 1
    if not cols["lumen_p0"]:
        raise InputError("graph: no branch has a segment of non-zero length")
    out = {k: np.asarray(v) for k, v in cols.items()}
    out["lumen_p0"] = out["lumen_p0"].reshape(-1, 3).astype(np.float64)
    out["lumen_p1"] = out["lumen_p1"].reshape(-1, 3).astype(np.float64)
    out["lumen_branch"] = out["lumen_branch"].astype(np.int64)
    out["lumen_segment"] = out["lumen_segment"].astype(np.int64)
    return out


def lumen_from_sections(sections: dict) -> dict:
    """Lumen round cones between consecutive cross-sections (``VesselSurface.sections``:
    branch id -> object with ``s (m,)``, ``centers (m, 3)``, ``radii (m,)``, mm), as the
    ``lumen_*`` arrays of ``vessel.npz``; zero-length pairs are dropped."""
    cols = {k: [] for k in _LUMEN_KEYS}
    for bid in sorted(sections):
        sec = sections[bid]
        c = np.asarray(sec.centers, float).reshape(-1, 3)
        r = np.asarray(sec.radii, float).reshape(-1)
        s = np.asarray(sec.s, float).reshape(-1)
        keep = np.linalg.norm(np.diff(c, axis=0), axis=1) > 0
        i = np.nonzero(keep)[0]
        cols["lumen_p0"].append(c[i])
        cols["lumen_p1"].append(c[i + 1])
        cols["lumen_r0"].append(r[i])
        cols["lumen_r1"].append(r[i + 1])
        cols["lumen_branch"].append(np.full(len(i), bid, np.int64))
        cols["lumen_segment"].append(np.arange(len(i), dtype=np.int64))
        cols["lumen_s0"].append(s[i])
        cols["lumen_s1"].append(s[i + 1])
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    if len(out["lumen_p0"]) == 0:
        raise InputError("sections: no pair of distinct consecutive cross-sections")
    return out


def _triangulate(surface):
    """(vertices (v,3), faces (t,3), face_branch (t,)) from a PolyMesh-like object, a
    VesselSurface-like object (its last level) or a tuple."""
    if hasattr(surface, "levels"):
        surface = surface.levels[-1]
    if isinstance(surface, (tuple, list)):
        if len(surface) == 2:
            v, f = surface
            fb = None
        elif len(surface) == 3:
            v, f, fb = surface
        else:
            raise InputError(f"surface: a tuple of {len(surface)} items, expected (vertices, faces[, face_branch])")
        return v, f, fb
    if all(hasattr(surface, k) for k in ("vertices", "counts", "indices")):
        counts = np.asarray(surface.counts, np.int64)
        idx = np.asarray(surface.indices, np.int64)
        if np.any(counts < 3):
            raise InputError("surface: a face has fewer than 3 vertices")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        fb_in = getattr(surface, "face_branch", None)
        fb_in = np.full(len(counts), -1, np.int64) if fb_in is None else np.asarray(fb_in, np.int64)
        tris, fbs = [], []
        for c in np.unique(counts):
            sel = np.nonzero(counts == c)[0]
            base = starts[sel]
            for k in range(1, c - 1):  # fan
                tris.append(np.stack([idx[base], idx[base + k], idx[base + k + 1]], axis=1))
                fbs.append(fb_in[sel])
        return np.asarray(surface.vertices, float), np.concatenate(tris), np.concatenate(fbs)
    raise InputError(f"surface: {type(surface).__name__} is not a PolyMesh, VesselSurface or "
                     "(vertices, faces[, face_branch]) tuple")


def _point_segment_distance(x, a, b):
    """Distances (m, k) from points x (m,3) to segments a->b (k,3)."""
    ab = b - a
    l2 = np.einsum("ij,ij->i", ab, ab)
    l2 = np.where(l2 > 0, l2, 1.0)
    t = np.einsum("mkj,kj->mk", x[:, None, :] - a[None], ab) / l2
    t = np.clip(t, 0.0, 1.0)
    c = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(x[:, None, :] - c, axis=2)


def _fibonacci_dirs(n):
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)



def _seed_grid(X, S, So, lo, h, dims, *, workers=1, n_seed=4, near_cells=2.5):
    """Per cell (x fastest): an upper bound on the distance from its centre to the union's
    boundary, ``max(d(c, X), d(c, S))`` (X: points of the union, S: points outside it), and up
    to ``n_seed`` owners of the nearest outside samples. Exact nearest-sample distances
    (k-d tree) within ``near_cells`` cells of a sample; elsewhere the Euclidean distance
    transform of the occupied cells plus half a cell diagonal, which bounds them from above."""
    from scipy.ndimage import distance_transform_edt
    from scipy.spatial import cKDTree

    nx, ny, nz = (int(d) for d in dims)
    half_diag = 0.5 * np.sqrt(3.0) * h

    def cells_of(Z):
        c = np.clip(np.floor((Z - lo) / h).astype(np.int64), 0, [nx - 1, ny - 1, nz - 1])
        return (c[:, 2] * ny + c[:, 1]) * nx + c[:, 0]

    def edt(Z):
        occ = np.ones(nx * ny * nz, bool)
        cz = cells_of(Z)
        occ[cz] = False
        d, ind = distance_transform_edt(occ.reshape(nz, ny, nx), return_indices=True)
        return d.ravel() * h + half_diag, ((ind[0] * ny + ind[1]) * nx + ind[2]).ravel(), cz

    dX, _, _ = edt(X)
    dS, nearest_cell, cS = edt(S)
    ub = np.maximum(dX, dS)
    # seeds from the nearest occupied cell: owners of the samples in it
    order = np.argsort(cS, kind="stable")
    cs_sorted = cS[order]
    first = np.searchsorted(cs_sorted, nearest_cell)
    seeds = np.full((len(ub), n_seed), -1, np.int64)
    seeds[:, 0] = So[order[np.minimum(first, len(order) - 1)]]
    # near the wall: exact distances and the owners of the nearest outside samples
    near = np.nonzero(np.minimum(dX, dS) <= near_cells * h + half_diag)[0]
    if len(near):
        iz, rem = np.divmod(near, nx * ny)
        iy, ix = np.divmod(rem, nx)
        centres = lo + h * (np.stack([ix, iy, iz], axis=1) + 0.5)
        d_in = cKDTree(X).query(centres, k=1, workers=workers)[0]
        kq = min(len(S), 8)
        dist, idx = cKDTree(S).query(centres, k=kq, workers=workers)
        if kq == 1:
            dist, idx = dist[:, None], idx[:, None]
        ub[near] = np.maximum(dist[:, 0], d_in)
        own = So[idx]
        sd = np.full((len(near), n_seed), -1, np.int64)
        sd[:, 0] = own[:, 0]
        filled = np.ones(len(near), np.int64)
        for c in range(1, kq):
            cand = own[:, c]
            new = np.all(sd != cand[:, None], axis=1) & (filled < n_seed)
            rows = np.nonzero(new)[0]
            sd[rows, filled[rows]] = cand[rows]
            filled[rows] += 1
        seeds[near] = sd
    return ub, seeds


def _pseudo_normals(v, f):
    """Angle-weighted vertex normals (v,3) and edge normals (t,3,3) (edge k of a face is the one
    opposite its vertex k; sum of the unit normals of the faces sharing it), unnormalised
    directions are fine for a sign test."""
    t = v[f]
    fn = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    vn = np.zeros_like(v)
    for k in range(3):
        e1 = t[:, (k + 1) % 3] - t[:, k]
        e2 = t[:, (k + 2) % 3] - t[:, k]
        cosang = np.einsum("ij,ij->i", e1, e2) / np.maximum(
            np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1), 1e-300)
        ang = np.arccos(np.clip(cosang, -1.0, 1.0))
        np.add.at(vn, f[:, k], ang[:, None] * fn)
    a = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])  # edge k = (v[k+1], v[k+2])
    b = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    key = np.minimum(a, b).astype(np.int64) * (len(v) + 1) + np.maximum(a, b)
    uniq, inv = np.unique(key, return_inverse=True)
    acc = np.zeros((len(uniq), 3))
    fn3 = np.concatenate([fn, fn, fn])
    np.add.at(acc, inv, fn3)
    en = acc[inv].reshape(3, len(f), 3).transpose(1, 0, 2)
    return vn, en


def _cross3(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


_FIB_CACHE: dict = {}


def _wall_samples(P: dict, h: float):
    """Points on each primitive's surface about ``h`` apart, with the outward normals there:
    (X (m,3) local mm, normals (m,3), owner (m,))."""
    A, B, C = P["A"], P["B"], P["C"]
    xs, ns, owners = [], [], []
    for j in range(len(A)):
        a, r0 = A[j, :3], A[j, 3]
        e, ln = B[j, :3], B[j, 3]
        r1, sn, cs = C[j, 0], C[j, 1], C[j, 2]
        u1 = _cross3(e, (1.0, 0.0, 0.0) if abs(e[0]) < 0.9 else (0.0, 1.0, 0.0))
        u1 = u1 / np.sqrt(u1 @ u1)
        u2 = _cross3(e, u1)
        rmax = max(r0, r1)
        nphi = int(np.clip(np.ceil(2 * np.pi * rmax / h), 8, 64))
        phi = 2 * np.pi * (np.arange(nphi) + 0.5) / nphi
        ring = np.cos(phi)[:, None] * u1 + np.sin(phi)[:, None] * u2  # (nphi, 3)
        nsph = int(np.clip(np.ceil(4 * np.pi * rmax * rmax / (h * h)), 16, 512))
        if nsph not in _FIB_CACHE:
            _FIB_CACHE[nsph] = _fibonacci_dirs(nsph)
        dirs = _FIB_CACHE[nsph]
        dirs = dirs[:, 0:1] * u1 + dirs[:, 1:2] * u2 + dirs[:, 2:3] * e
        if ln <= 0:
            pts, nrm = a + r0 * dirs, dirs
        else:
            de = dirs @ e
            dp = np.sqrt(np.maximum(0.0, 1.0 - de * de))
            tau = de * cs - dp * sn
            da, db = dirs[tau <= 0], dirs[tau >= 0]
            # lateral: from the tangent circle on sphere A to the one on sphere B
            ta = np.array([r0 * sn, r0 * cs])
            tb = np.array([ln + r1 * sn, r1 * cs])
            nt = int(np.clip(np.ceil(np.hypot(*(tb - ta)) / h) + 1, 2, 256))
            t = np.linspace(0.0, 1.0, nt)
            uv = ta[None] + t[:, None] * (tb - ta)[None]  # (nt, 2)
            lat = (a + uv[:, 0:1, None] * e[None, None, :] + uv[:, 1:2, None] * ring[None]).reshape(-1, 3)
            latn = np.broadcast_to(sn * e + cs * ring, (nt, nphi, 3)).reshape(-1, 3)
            pts = np.concatenate([a + r0 * da, a + ln * e + r1 * db, lat])
            nrm = np.concatenate([da, db, latn])
        xs.append(pts)
        ns.append(nrm)
        owners.append(np.full(len(pts), j, np.int64))
    return np.concatenate(xs), np.concatenate(ns), np.concatenate(owners)
