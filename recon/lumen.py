"""The true lumen of a traced tree and a surface's accuracy against it (issue 19's measure).

The true lumen of an SWC tree is the union of *round cones* (the convex hull of two spheres: a
capsule whose radius varies linearly) between each sample and its parent, at the file's radii.
A VMTK centerline or a ``graph.json`` gives the same union over the consecutive samples of each
branch. :func:`lumen_accuracy` measures a meshed surface against it in both directions:

* surface -> lumen: |signed distance| to the union of area-uniform samples of the surface;
* lumen -> surface: distance to the surface of area-uniform samples of the union's boundary
  (so a surface cannot win by leaving parts out);

each as RMS, P99 and max, in total and per part: *joints* (within ``joint_mm`` of a node of
degree >= 3), *ends* (within ``end_mm`` of a leaf) and *tubes* (the rest), plus the RMS of the
minimal principal curvature kappa1 (:func:`recon.metrics.curvature_rms`) on the tube walls.

Outside the union the signed distance is exact (the minimum over the cones, with a search bound
that visits every cone that can be nearer). Inside, the minimum over the cones is the depth in
the deepest cone, a lower bound of the depth in the union that equals it except near a crease
where two cones meet (the inner side of a joint). All lengths are millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["RoundCones", "lumen_from_swc", "lumen_from_graph", "round_cone_sdf", "round_cone_sdf_grad",
           "lumen_sdf", "nearest_cones",
           "sample_lumen_boundary", "lumen_parts", "lumen_accuracy", "tube_kappa1_rms"]


@dataclass(frozen=True)
class RoundCones:
    """A union of round cones, and the tree's nodes that name the parts of a surface.

    Attributes
    ----------
    p0, p1 : (n, 3) float64, mm
        Axis end points of each cone (p0 == p1 is a sphere).
    r0, r1 : (n,) float64, mm
        Radii at ``p0`` and ``p1``, > 0.
    joints : (j, 3) float64, mm
        Nodes of degree >= 3 (branch points).
    ends : (e, 3) float64, mm
        Nodes of degree 1 (leaves and roots).
    """

    p0: np.ndarray
    p1: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    joints: np.ndarray
    ends: np.ndarray

    def __len__(self) -> int:
        return len(self.p0)


def lumen_from_swc(path, *, units: str = "mm") -> RoundCones:
    """The true lumen of an SWC file: one round cone per sample with a parent (file radii).

    A sample's degree counts its parent link and its children; degree >= 3 is a joint,
    degree 1 an end.
    """
    from .graph_io import read_swc_samples

    s = read_swc_samples(path, units=units)
    child = np.nonzero(s["parent"] >= 0)[0]
    par = s["parent"][child]
    deg = (s["parent"] >= 0).astype(np.int64) + np.bincount(par, minlength=len(s["xyz"]))
    xyz, rad = s["xyz"], s["radius"]
    if not len(child):
        raise InputError(f"{path}: SWC file has no sample with a parent; no lumen to measure against")
    return RoundCones(xyz[par].copy(), xyz[child].copy(), rad[par].copy(), rad[child].copy(),
                      xyz[deg >= 3].copy(), xyz[deg == 1].copy())


def lumen_from_graph(graph) -> RoundCones:
    """The union of round cones between consecutive samples of every branch of ``graph``
    (a :class:`~recon.graph.VascularGraph`, mm); joints and ends from the graph's degrees."""
    p0, p1, r0, r1 = [], [], [], []
    for b in graph.branches.values():
        p0.append(b.points[:-1])
        p1.append(b.points[1:])
        r0.append(b.radii[:-1])
        r1.append(b.radii[1:])
    deg = graph.degrees()
    nodes = lambda keep: np.array([graph.nodes[n] for n, d in deg.items() if keep(d)]).reshape(-1, 3)
    return RoundCones(np.concatenate(p0), np.concatenate(p1), np.concatenate(r0), np.concatenate(r1),
                      nodes(lambda d: d >= 3), nodes(lambda d: d == 1))


def round_cone_sdf(points, p0, p1, r0, r1) -> np.ndarray:
    """Signed distance (mm, negative inside) of ``points[i]`` to the round cone ``i``.

    Parameters
    ----------
    points, p0, p1 : (n, 3) float64, mm
    r0, r1 : (n,) float64, mm

    The cone is the convex hull of the spheres (p0, r0) and (p1, r1): along its axis, with
    ``s = (r0 - r1) / L`` (L the axis length) the side's slope, a point whose coordinate along
    the side (``x c - y s``, c = sqrt(1 - s^2)) lies before 0 is nearest the first sphere, one
    after ``L c`` the second, and one between is at ``x s + y c - r0`` from the side. Where one
    sphere holds the other (``|r0 - r1| >= L``) the cone is the larger sphere.
    """
    x = np.asarray(points, float)
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    ra, rb = np.asarray(r0, float), np.asarray(r1, float)
    ab = b - a
    L = np.linalg.norm(ab, axis=1)
    da = np.linalg.norm(x - a, axis=1) - ra
    db = np.linalg.norm(x - b, axis=1) - rb
    out = np.minimum(da, db)
    ok = L > np.abs(ra - rb)
    if np.any(ok):
        u = ab[ok] / L[ok, None]
        w = x[ok] - a[ok]
        xa = np.einsum("ij,ij->i", w, u)
        ya = np.linalg.norm(w - xa[:, None] * u, axis=1)
        s = (ra[ok] - rb[ok]) / L[ok]
        c = np.sqrt(np.maximum(1.0 - s * s, 0.0))
        k = xa * c - ya * s
        side = xa * s + ya * c - ra[ok]
        out[ok] = np.where(k < 0.0, da[ok], np.where(k > L[ok] * c, db[ok], side))
    return out


def round_cone_sdf_grad(points, p0, p1, r0, r1) -> tuple[np.ndarray, np.ndarray]:
    """:func:`round_cone_sdf` and its gradient (the unit outward normal of the cone's boundary at
    the nearest point; ``points - d * grad`` is that point), ``(n,)`` and ``(n, 3)``."""
    x = np.asarray(points, float)
    a, b = np.asarray(p0, float), np.asarray(p1, float)
    ra, rb = np.asarray(r0, float), np.asarray(r1, float)

    def unit(v):
        n = np.linalg.norm(v, axis=1, keepdims=True)
        return v / np.maximum(n, 1e-300), n[:, 0]

    ga, na = unit(x - a)
    gb, nb = unit(x - b)
    da, db = na - ra, nb - rb
    use_b = db < da
    d = np.where(use_b, db, da)
    g = np.where(use_b[:, None], gb, ga)
    ab = b - a
    L = np.linalg.norm(ab, axis=1)
    ok = L > np.abs(ra - rb)
    if np.any(ok):
        u = ab[ok] / L[ok, None]
        w = x[ok] - a[ok]
        xa = np.einsum("ij,ij->i", w, u)
        radial, ya = unit(w - xa[:, None] * u)
        s = (ra[ok] - rb[ok]) / L[ok]
        c = np.sqrt(np.maximum(1.0 - s * s, 0.0))
        k = xa * c - ya * s
        side = xa * s + ya * c - ra[ok]
        gs = s[:, None] * u + c[:, None] * radial
        before, after = k < 0.0, k > L[ok] * c
        dd = np.where(before, da[ok], np.where(after, db[ok], side))
        gg = np.where(before[:, None], ga[ok], np.where(after[:, None], gb[ok], gs))
        d[ok], g[ok] = dd, gg
    return d, g


def nearest_cones(points, lumen: RoundCones, *, k: int = 8, allowed=None):
    """For each point, the cone of least signed distance among the ``k`` with the nearest axis
    midpoints (the union's distance wherever its nearest cone is among them), optionally only
    among cones that ``allowed(point index (m,), cone index (m,)) -> (m,) bool`` accepts.

    Returns ``(d (m,), grad (m, 3), cone (m,) int64)``; a point with no allowed cone gets
    ``d = inf`` and ``cone = -1``.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float).reshape(-1, 3)
    mid, _ = _extents(lumen)
    k = int(min(k, len(lumen)))
    _, j = cKDTree(mid).query(pts, k=k)
    j = j.reshape(len(pts), k)
    ii = np.repeat(np.arange(len(pts)), k)
    jj = j.ravel()
    if allowed is not None:
        keep = allowed(ii, jj)
        ii, jj = ii[keep], jj[keep]
    d = np.full(len(pts) * k, np.inf)
    slot = ii * k + (np.arange(len(ii)) - np.searchsorted(ii, ii))   # position among the point's cones
    d[slot] = round_cone_sdf(pts[ii], lumen.p0[jj], lumen.p1[jj], lumen.r0[jj], lumen.r1[jj])
    cone_at = np.full(len(pts) * k, -1, np.int64)
    cone_at[slot] = jj
    d = d.reshape(len(pts), k)
    best = np.argmin(d, axis=1)
    rows = np.arange(len(pts))
    dist = d[rows, best]
    cone = np.where(np.isfinite(dist), cone_at.reshape(len(pts), k)[rows, best], -1)
    grad = np.zeros((len(pts), 3))
    has = cone >= 0
    if np.any(has):
        c = cone[has]
        dist[has], grad[has] = round_cone_sdf_grad(pts[has], lumen.p0[c], lumen.p1[c], lumen.r0[c], lumen.r1[c])
    return dist, grad, cone


def _extents(lumen: RoundCones):
    mid = 0.5 * (lumen.p0 + lumen.p1)
    ext = 0.5 * np.linalg.norm(lumen.p1 - lumen.p0, axis=1) + np.maximum(lumen.r0, lumen.r1)
    return mid, ext


def lumen_sdf(points, lumen: RoundCones, *, k: int = 24, chunk: int = 50_000) -> np.ndarray:
    """Signed distance (mm) of ``points`` ((m, 3) mm) to the union ``lumen``: the minimum over
    its cones (exact outside; inside, the depth in the deepest cone).

    Each point first takes the ``k`` cones with the nearest axis midpoints; a cone ``i`` can
    only be nearer where ``|x - mid_i| - ext_i`` (``ext_i`` = half the axis plus the larger
    radius) is below that answer, so a point whose k-th midpoint is farther than the answer plus
    the largest extent is done, and the others look at every cone within that reach.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float).reshape(-1, 3)
    n = len(lumen)
    if n == 0:
        raise InputError("the lumen has no cones")
    mid, ext = _extents(lumen)
    tree = cKDTree(mid)
    k = int(min(k, n))
    emax = float(ext.max())
    out = np.empty(len(pts))
    for lo in range(0, len(pts), chunk):
        x = pts[lo:lo + chunk]
        dist, j = tree.query(x, k=k)
        dist, j = dist.reshape(len(x), k), j.reshape(len(x), k)
        d = round_cone_sdf(np.repeat(x, k, axis=0), lumen.p0[j.ravel()], lumen.p1[j.ravel()],
                           lumen.r0[j.ravel()], lumen.r1[j.ravel()]).reshape(len(x), k)
        best = d.min(axis=1)
        open_ = np.nonzero((dist[:, -1] - emax < best) & (k < n))[0]
        if len(open_):
            reach = np.maximum(best[open_] + emax, 0.0) * (1 + 1e-9) + 1e-9
            lists = tree.query_ball_point(x[open_], reach)
            cnt = np.fromiter((len(v) for v in lists), dtype=np.int64, count=len(lists))
            if cnt.sum():
                jj = np.fromiter((c for v in lists for c in v), dtype=np.int64, count=int(cnt.sum()))
                ii = np.repeat(np.arange(len(open_)), cnt)
                dd = round_cone_sdf(x[open_][ii], lumen.p0[jj], lumen.p1[jj], lumen.r0[jj], lumen.r1[jj])
                m = np.full(len(open_), np.inf)
                np.minimum.at(m, ii, dd)
                best[open_] = np.minimum(best[open_], m)
        out[lo:lo + chunk] = best
    return out


def _frame(u):
    """Two unit vectors orthogonal to each row of ``u`` ((n, 3), unit) and to each other."""
    t = np.where(np.abs(u[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(u, t)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(u, e1)


def _sample_cones(lumen: RoundCones, n: int, rng) -> np.ndarray:
    """``n`` points uniform over the summed surface area of the cones (each cone's own
    boundary: its side band and its two exposed sphere caps; a degenerate cone, its sphere)."""
    a, b, ra, rb = lumen.p0, lumen.p1, lumen.r0, lumen.r1
    ab = b - a
    L = np.linalg.norm(ab, axis=1)
    cone = L > np.abs(ra - rb)
    u = np.where(cone[:, None], ab / np.where(L > 0, L, 1.0)[:, None], np.array([[0, 0, 1.0]]))
    s = np.where(cone, (ra - rb) / np.where(L > 0, L, 1.0), 0.0)
    c = np.sqrt(np.maximum(1 - s * s, 0.0))
    big = np.where(ra >= rb, 0, 1)
    rbig = np.maximum(ra, rb)
    # areas: side (a frustum of slant L c between circle radii ra c and rb c), cap a (cos from
    # -1 to s), cap b (cos from s to 1); a sphere holding the other: the whole sphere
    side = np.where(cone, np.pi * (ra + rb) * c * L * c, 0.0)
    cap_a = np.where(cone, 2 * np.pi * ra ** 2 * (1 + s), np.where(big == 0, 4 * np.pi * rbig ** 2, 0.0))
    cap_b = np.where(cone, 2 * np.pi * rb ** 2 * (1 - s), np.where(big == 1, 4 * np.pi * rbig ** 2, 0.0))
    parts = np.stack([side, cap_a, cap_b], axis=1).ravel()
    pick = rng.choice(len(parts), size=n, p=parts / parts.sum())
    ci, part = pick // 3, pick % 3
    e1, e2 = _frame(u[ci])
    phi = rng.uniform(0, 2 * np.pi, n)
    ring = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    out = np.empty((n, 3))
    # side: radius rho(t) linear in t, area density proportional to rho
    m = part == 0
    if np.any(m):
        i = ci[m]
        pa, pb = ra[i] * c[i], rb[i] * c[i]
        U = rng.random(m.sum())
        dr = pb - pa
        t = np.where(np.abs(dr) > 1e-12 * (pa + pb),
                     (np.sqrt(pa ** 2 + (pb ** 2 - pa ** 2) * U) - pa) / np.where(np.abs(dr) > 0, dr, 1.0), U)
        ca = a[i] + (ra[i] * s[i])[:, None] * u[i]
        cb = b[i] + (rb[i] * s[i])[:, None] * u[i]
        out[m] = ca + t[:, None] * (cb - ca) + (pa + t * dr)[:, None] * ring[m]
    for which, centre, rad, lo, hi in ((1, a, ra, -1.0, None), (2, b, rb, None, 1.0)):
        m = part == which
        if not np.any(m):
            continue
        i = ci[m]
        whole = ~cone[i]
        lo_ = np.where(whole, -1.0, lo if lo is not None else s[i])
        hi_ = np.where(whole, 1.0, hi if hi is not None else s[i])
        cz = lo_ + (hi_ - lo_) * rng.random(m.sum())          # Archimedes: uniform in cos
        sz = np.sqrt(np.maximum(1 - cz * cz, 0.0))
        cen = np.where(whole[:, None], np.where((big[i] == 0)[:, None], a[i], b[i]), centre[i])
        rr = np.where(whole, rbig[i], rad[i])
        out[m] = cen + rr[:, None] * (cz[:, None] * u[i] + sz[:, None] * ring[m])
    return out


def sample_lumen_boundary(lumen: RoundCones, n: int, *, seed: int = 0, tol_mm: float = 1e-6) -> np.ndarray:
    """At least ``n`` points uniform over the area of the union's boundary, ``(>= n, 3) mm``:
    uniform samples of every cone's own boundary, without those inside the union (deeper than
    ``tol_mm`` in another cone)."""
    n = int(n)
    if n < 1:
        raise InputError(f"n={n}; expected at least one sample")
    rng = np.random.default_rng(seed)
    kept, total = [], 0
    batch = int(1.6 * n) + 100
    for _ in range(50):
        p = _sample_cones(lumen, batch, rng)
        p = p[lumen_sdf(p, lumen) > -tol_mm]
        kept.append(p)
        total += len(p)
        if total >= n:
            break
        frac = max(total / (batch * len(kept)), 0.02)
        batch = int(min(20 * n, (n - total) / frac * 1.2 + 1000))
    return np.concatenate(kept)[:max(n, 1)] if total >= n else np.concatenate(kept)


def lumen_parts(points, lumen: RoundCones, *, joint_mm: float = 3.0, end_mm: float = 2.0) -> np.ndarray:
    """Part of each point: 0 tube, 1 joint (within ``joint_mm`` of a joint node), 2 end (within
    ``end_mm`` of an end node, and not a joint), ``(m,) int8``."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float).reshape(-1, 3)
    part = np.zeros(len(pts), np.int8)
    if len(lumen.ends):
        d, _ = cKDTree(lumen.ends).query(pts, distance_upper_bound=end_mm)
        part[d <= end_mm] = 2
    if len(lumen.joints):
        d, _ = cKDTree(lumen.joints).query(pts, distance_upper_bound=joint_mm)
        part[d <= joint_mm] = 1
    return part


_PARTS = {"tubes": 0, "joints": 1, "ends": 2}


def _stats(d: np.ndarray) -> dict:
    if len(d) == 0:
        return {"rms": None, "p99": None, "max": None, "n": 0}
    return {"rms": float(np.sqrt(np.mean(d * d))), "p99": float(np.percentile(d, 99)),
            "max": float(d.max()), "n": int(len(d))}


def lumen_accuracy(mesh, lumen: RoundCones, *, n_samples: int = 100_000, seed: int = 0,
                   joint_mm: float = 3.0, end_mm: float = 2.0, keep_samples: bool = False) -> dict:
    """Distances between a surface and the true lumen, both ways, in total and per part.

    Parameters
    ----------
    mesh : :class:`~recon.polymesh.PolyMesh` (or anything :func:`recon.metrics.as_polymesh` takes), mm.
    lumen : :class:`RoundCones`.
    n_samples : area-uniform samples of each surface (at least 40 000 for the issue's figures).
    keep_samples : also return the sample points, their distances and parts (arrays).

    Returns
    -------
    dict: ``to_lumen`` and ``from_lumen``, each ``{"all"|"tubes"|"joints"|"ends": {"rms", "p99",
    "max", "n"}}`` (mm; ``to_lumen`` samples the surface and measures |signed distance| to the
    union, ``from_lumen`` samples the union's boundary and measures to the surface).
    """
    from .metrics import _Target, as_polymesh, sample_surface

    m = as_polymesh(mesh)
    if n_samples < 1:
        raise InputError(f"n_samples={n_samples}; expected at least one sample")
    ps, _ = sample_surface(m, n_samples, seed=seed)
    d_to = np.abs(lumen_sdf(ps, lumen))
    part_to = lumen_parts(ps, lumen, joint_mm=joint_mm, end_mm=end_mm)
    pl = sample_lumen_boundary(lumen, n_samples, seed=seed + 1)
    d_from = _Target(m).distance(pl)
    part_from = lumen_parts(pl, lumen, joint_mm=joint_mm, end_mm=end_mm)
    out = {}
    for key, d, part in (("to_lumen", d_to, part_to), ("from_lumen", d_from, part_from)):
        out[key] = {"all": _stats(d), **{name: _stats(d[part == v]) for name, v in _PARTS.items()}}
    if keep_samples:
        out["samples"] = {"surface": ps, "surface_distance": d_to, "surface_part": part_to,
                          "lumen": pl, "lumen_distance": d_from, "lumen_part": part_from}
    return out


def tube_kappa1_rms(mesh, lumen: RoundCones, *, joint_mm: float = 3.0, end_mm: float = 2.0) -> float | None:
    """Area-weighted RMS (1/mm) of the minimal curvature kappa1 over the vertices of ``mesh`` on
    tube walls (neither joints nor ends, :func:`lumen_parts`), as the paper measures smoothness
    (:func:`recon.metrics.curvature_rms`); None when no vertex is on a tube."""
    from .metrics import as_polymesh, curvature_rms

    m = as_polymesh(mesh)
    tube = lumen_parts(m.vertices, lumen, joint_mm=joint_mm, end_mm=end_mm) == 0
    if not tube.any():
        return None
    return float(curvature_rms(m, vertex_mask=tube).kappa1_rms)
