"""Distance queries (vascsim.query) against brute-force NumPy references, on every device.

Truth used here:

* one round cone (convex hull of two balls) is the union of the balls swept between
  them, so its signed distance is ``min_t |p - c(t)| - r(t)`` (convex in t), which
  golden-section search gives to ~1e-13 mm; ``_rc_sdf`` (closed form, fast) is checked
  against it and then used for the larger references;
* outside the union: distance = min over primitives (exact);
* inside: the distance to the union's boundary, from dense wall samples certified to be
  outside every other primitive (exact up to the sampling gap ``SAMPLE_H``);
* mesh: libigl's ``signed_distance`` (pseudonormal) and ``point_mesh_squared_distance``.
"""

from __future__ import annotations

import numpy as np
import pytest

wp = pytest.importorskip("warp")

from recon.errors import InputError  # noqa: E402
from vascsim.query import (  # noqa: E402
    STATUS_BOUND,
    STATUS_EXACT,
    STATUS_FAR,
    STATUS_INVALID,
    VesselQuery,
    lumen_from_graph,
)

# float32 on coordinates of a few hundred mm: the query shifts to the scene centre, so
# local coordinates are tens of mm (ulp ~2e-6 mm); a few dozen ulps of slack.
ATOL_MM = 1e-4
NORMAL_ATOL = 1e-3  # unit normals, float32 (looser where p is within ~1e-2 mm of the wall)
SAMPLE_H = 0.02  # wall-sample spacing of the inside reference, mm (x r for thin vessels)
CREASE_REL = 1e-3  # inside, on creases the depth is accepted within 1e-3 x depth (vascsim.query docs)
MESH_ATOL_MM = 2e-4  # float32 mesh query vs float64 libigl
OFFSET = np.array([150.0, -80.0, 40.0])  # real scans sit hundreds of mm from the origin

wp.config.quiet = True
wp.init()


# ----------------------------------------------------------------------------- references
def _golden_sdf(P, a, b, ra, rb, iters=90):
    """min over t in [0,1] of |P - (a + t (b - a))| - (ra + t (rb - ra)); broadcasting."""
    P, a, b = np.asarray(P, float), np.asarray(a, float), np.asarray(b, float)
    ra, rb = np.asarray(ra, float), np.asarray(rb, float)

    def g(t):
        c = a + t[..., None] * (b - a)
        return np.linalg.norm(P - c, axis=-1) - (ra + t * (rb - ra))

    shape = np.broadcast_shapes(P.shape[:-1], a.shape[:-1], ra.shape)
    lo, hi = np.zeros(shape), np.ones(shape)
    ph = (np.sqrt(5.0) - 1) / 2
    x1, x2 = hi - ph * (hi - lo), lo + ph * (hi - lo)
    f1, f2 = g(x1), g(x2)
    for _ in range(iters):
        left = f1 < f2
        hi = np.where(left, x2, hi)
        lo = np.where(left, lo, x1)
        x2n = np.where(left, x1, lo + ph * (hi - lo))
        x1n = np.where(left, hi - ph * (hi - lo), x2)
        x1, x2 = x1n, x2n
        f1, f2 = g(x1), g(x2)
    return np.minimum(np.minimum(f1, f2), np.minimum(g(np.zeros(shape)), g(np.ones(shape))))


def _rc_sdf(P, a, b, ra, rb):
    """Closed-form round-cone SDF (2-D profile), float64, broadcasting; checked against _golden_sdf."""
    P, a, b = np.asarray(P, float), np.asarray(a, float), np.asarray(b, float)
    ra, rb = np.asarray(ra, float), np.asarray(rb, float)
    d = b - a
    ln = np.linalg.norm(d, axis=-1)
    safe = np.where(ln > 0, ln, 1.0)
    e = d / safe[..., None]
    x = P - a
    u = np.sum(x * e, axis=-1)
    v = np.linalg.norm(x - u[..., None] * e, axis=-1)
    sphere = ln <= np.abs(ra - rb)
    sn = np.where(sphere, 0.0, (ra - rb) / safe)
    cs = np.sqrt(np.maximum(0.0, 1 - sn * sn))
    tau = u * cs - v * sn
    da = np.linalg.norm(x, axis=-1) - ra
    db = np.linalg.norm(P - b, axis=-1) - rb
    lat = u * sn + v * cs - ra
    out = np.where(tau <= 0, da, np.where(tau >= ln * cs, db, lat))
    return np.where(sphere, np.minimum(da, db), out)


def _union_min_sdf(P, L):
    """(m,) min over primitives and (m,) argmin, float64."""
    f = _rc_sdf(P[:, None, :], L["lumen_p0"][None], L["lumen_p1"][None], L["lumen_r0"][None], L["lumen_r1"][None])
    return f.min(axis=1), f.argmin(axis=1), f


def _dense_wall(L, h):
    """Wall samples of every primitive ~h apart, kept only where outside every other primitive."""
    xs = []
    for j in range(len(L["lumen_p0"])):
        a, b = L["lumen_p0"][j], L["lumen_p1"][j]
        ra, rb = L["lumen_r0"][j], L["lumen_r1"][j]
        d = b - a
        ln = np.linalg.norm(d)
        e = d / ln
        u1 = np.cross(e, [1.0, 0, 0] if abs(e[0]) < 0.9 else [0, 1.0, 0])
        u1 /= np.linalg.norm(u1)
        u2 = np.cross(e, u1)
        sn = (ra - rb) / ln
        cs = np.sqrt(1 - sn * sn)
        rmax = max(ra, rb)
        nphi = int(np.ceil(2 * np.pi * rmax / h))
        phi = np.linspace(0, 2 * np.pi, nphi, endpoint=False)
        ring = np.cos(phi)[:, None] * u1 + np.sin(phi)[:, None] * u2
        # caps: latitude/longitude grids on both spheres, kept where they belong to the hull
        nth = int(np.ceil(np.pi * rmax / h)) + 1
        th = np.linspace(0, np.pi, nth)
        dirs = (np.cos(th)[:, None, None] * e + np.sin(th)[:, None, None] * ring[None]).reshape(-1, 3)
        de = dirs @ e
        dp = np.sqrt(np.maximum(0, 1 - de * de))
        tau = de * cs - dp * sn
        capa = a + ra * dirs[tau <= 0]
        capb = b + rb * dirs[tau >= 0]
        ta = np.array([ra * sn, ra * cs])
        tb = np.array([ln + rb * sn, rb * cs])
        nt = int(np.ceil(np.linalg.norm(tb - ta) / h)) + 1
        t = np.linspace(0, 1, nt)
        uv = ta + t[:, None] * (tb - ta)
        lat = (a + uv[:, 0:1, None] * e + uv[:, 1:2, None] * ring[None]).reshape(-1, 3)
        X = np.concatenate([capa, capb, lat])
        own = _rc_sdf(X, a, b, ra, rb)
        assert np.abs(own).max() < 1e-9, "wall sample off its own surface"
        others = np.delete(np.arange(len(L["lumen_p0"])), j)
        f = _rc_sdf(X[:, None, :], L["lumen_p0"][others][None], L["lumen_p1"][others][None],
                    L["lumen_r0"][others][None], L["lumen_r1"][others][None])
        xs.append(X[f.min(axis=1) >= 0])
    return np.concatenate(xs)


# ----------------------------------------------------------------------------- scenes
def _chain(points, radii, branch, out=None):
    out = out if out is not None else {k: [] for k in ("lumen_p0", "lumen_p1", "lumen_r0", "lumen_r1",
                                                         "lumen_branch", "lumen_segment", "lumen_s0", "lumen_s1")}
    points = np.asarray(points, float)
    radii = np.broadcast_to(np.asarray(radii, float), (len(points),))
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    for i in range(len(points) - 1):
        out["lumen_p0"].append(points[i])
        out["lumen_p1"].append(points[i + 1])
        out["lumen_r0"].append(radii[i])
        out["lumen_r1"].append(radii[i + 1])
        out["lumen_branch"].append(branch)
        out["lumen_segment"].append(i)
        out["lumen_s0"].append(s[i])
        out["lumen_s1"].append(s[i + 1])
    return out


def _finish(d):
    L = {k: np.asarray(v) for k, v in d.items()}
    L["lumen_p0"] = L["lumen_p0"] + OFFSET
    L["lumen_p1"] = L["lumen_p1"] + OFFSET
    return L


def scene_straight():
    x = np.linspace(0, 20, 9)
    return _finish(_chain(np.stack([x, 0 * x, 0 * x], 1), 1.0, 0))


def scene_tapered():
    t = np.linspace(0, 1, 10)
    pts = np.stack([20 * t, 3 * np.sin(3 * t), 2 * t * t], 1)
    return _finish(_chain(pts, 2.0 - 1.2 * t, 0))


def scene_y():
    d = _chain([[0, 0, 0], [0, 0, 4], [0, 0, 8], [0, 0, 10]], [1.6, 1.5, 1.5, 1.45], 0)
    a = np.deg2rad(35)
    for k, (sgn, r) in enumerate([(1, 1.1), (-1, 0.9)]):
        pts = [[0, 0, 10]] + [[sgn * s * np.sin(a) + 0.2 * s * s / 10, 0.1 * s, 10 + s * np.cos(a)] for s in (3, 6, 9)]
        _chain(pts, [1.45, r + 0.1, r, r - 0.05], k + 1, d)
    return _finish(d)


def scene_ring():
    th = np.linspace(0, 2 * np.pi, 25)
    pts = np.stack([8 * np.cos(th), 8 * np.sin(th), 0 * th], 1)
    pts[-1] = pts[0]
    return _finish(_chain(pts, 1.0, 0))


def scene_thin():
    t = np.linspace(0, 4 * np.pi, 30)
    pts = np.stack([0.6 * np.cos(t), 0.6 * np.sin(t), 0.25 * t], 1)
    return _finish(_chain(pts, 0.08, 3))


SCENES = {"straight": scene_straight, "tapered": scene_tapered, "y": scene_y, "ring": scene_ring,
          "thin": scene_thin}


def _scale(L):
    return float(np.median(np.concatenate([L["lumen_r0"], L["lumen_r1"]])))


def _near_points(L, n, rng, band):
    """Points within +-band*r of the wall (both sides), through random wall samples."""
    j = rng.integers(0, len(L["lumen_p0"]), n)
    t = rng.random(n)
    c = L["lumen_p0"][j] + t[:, None] * (L["lumen_p1"][j] - L["lumen_p0"][j])
    r = L["lumen_r0"][j] + t * (L["lumen_r1"][j] - L["lumen_r0"][j])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return c + d * (r * (1 + band * rng.uniform(-1, 1, n)))[:, None]


def _bbox_points(L, n, rng, pad=3.0):
    lo = np.minimum(L["lumen_p0"], L["lumen_p1"]).min(0) - pad
    hi = np.maximum(L["lumen_p0"], L["lumen_p1"]).max(0) + pad
    return lo + rng.random((n, 3)) * (hi - lo)


def _arclength_ref(L, j, q):
    a, b = L["lumen_p0"][j], L["lumen_p1"][j]
    d = b - a
    t = np.clip(np.sum((q - a) * d, 1) / np.sum(d * d, 1), 0, 1)
    return L["lumen_s0"][j] + t * (L["lumen_s1"][j] - L["lumen_s0"][j])


_QCACHE = {}


def _query(name, device, **kw):
    key = (name, device, tuple(sorted(kw.items())))
    if key not in _QCACHE:
        L = SCENES[name]()
        _QCACHE[key] = (VesselQuery.from_arrays(**L, device=device, **kw), L)
    return _QCACHE[key]


# ----------------------------------------------------------------------------- tests: reference
def test_closed_form_round_cone_matches_swept_balls():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=3) * 3, rng.normal(size=3) * 3
        ra, rb = rng.uniform(0.2, 2.5, 2)
        P = a + rng.normal(size=(400, 3)) * 3
        np.testing.assert_allclose(_rc_sdf(P, a, b, ra, rb), _golden_sdf(P, a, b, ra, rb), atol=1e-9)


# ----------------------------------------------------------------------------- tests: capsules
@pytest.mark.parametrize("name", list(SCENES))
def test_capsules_outside_exact(device, name):
    q, L = _query(name, device)
    rng = np.random.default_rng(1)
    r = _scale(L)
    P = np.concatenate([_near_points(L, 3000, rng, 0.5), _bbox_points(L, 2000, rng, pad=4 * r)])
    fmin, jmin, F = _union_min_sdf(P, L)
    out = fmin >= 0
    assert out.sum() > 1500
    res = q.query(P)
    d, c, n = res.distance[out], res.closest[out], res.normal[out]
    assert np.all(res.status[out] == STATUS_EXACT)
    np.testing.assert_allclose(d, fmin[out], atol=ATOL_MM)
    # the answering primitive is a nearest one (ties at shared joint spheres are either)
    j = res.index[out]
    np.testing.assert_allclose(F[out][np.arange(len(j)), j], fmin[out], atol=ATOL_MM)
    np.testing.assert_array_equal(res.branch[out], L["lumen_branch"][j])
    np.testing.assert_array_equal(res.segment[out], L["lumen_segment"][j])
    # wall point: on the union's boundary, at distance d from p, along the normal
    np.testing.assert_allclose(_union_min_sdf(c, L)[0], 0.0, atol=ATOL_MM)
    np.testing.assert_allclose(np.linalg.norm(P[out] - c, axis=1), d, atol=ATOL_MM)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=NORMAL_ATOL)
    far = d > 1e-2
    np.testing.assert_allclose(n[far], (P[out][far] - c[far]) / d[far, None], atol=NORMAL_ATOL)
    np.testing.assert_allclose(res.arclength[out], _arclength_ref(L, j, c), atol=ATOL_MM * 10)


@pytest.mark.heavy
@pytest.mark.parametrize("name", list(SCENES))
def test_capsules_inside_is_distance_to_union_boundary(device, name):
    q, L = _query(name, device)
    rng = np.random.default_rng(2)
    r = _scale(L)
    h = SAMPLE_H * max(1.0, r) if r >= 0.5 else SAMPLE_H * r * 5
    W = _dense_wall(L, h)
    from scipy.spatial import cKDTree

    tree = cKDTree(W)
    P = np.concatenate([_near_points(L, 3000, rng, 0.9), _bbox_points(L, 4000, rng, pad=0)])
    fmin, _, _ = _union_min_sdf(P, L)
    inside = fmin < -1e-6
    P = P[inside]
    fmin = fmin[inside]
    assert len(P) > 1000
    dref, _ = tree.query(P)  # >= true depth, by at most the sampling gap
    res = q.query(P)
    depth = -res.distance
    exact = res.status == STATUS_EXACT
    bound = res.status == STATUS_BOUND
    assert np.all(exact | bound)
    # exact answers: never deeper than a certified wall sample, within the sampling gap of it
    over = depth[exact] - dref[exact]
    assert np.all(over <= ATOL_MM + CREASE_REL * depth[exact]), float(np.max(over / depth[exact]))
    assert np.all(depth[exact] >= dref[exact] - h), float(np.max(dref[exact] - depth[exact]))
    # their wall points lie on the union's boundary, |p - closest| == depth
    c = res.closest[exact]
    np.testing.assert_allclose(_union_min_sdf(c, L)[0], 0.0, atol=ATOL_MM)
    np.testing.assert_allclose(np.linalg.norm(P[exact] - c, axis=1), depth[exact], atol=ATOL_MM)
    nrm = res.normal[exact]
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=NORMAL_ATOL)
    deep = depth[exact] > 1e-2
    np.testing.assert_allclose(nrm[deep], (c[deep] - P[exact][deep]) / depth[exact][deep, None], atol=NORMAL_ATOL)
    # never shallower than the min-SDF bound
    assert np.all(depth >= -fmin - ATOL_MM)
    # bound answers: exactly the min-SDF, conservative, and rare
    np.testing.assert_allclose(res.distance[bound], fmin[bound], atol=ATOL_MM)
    assert np.all(depth[bound] <= dref[bound] + ATOL_MM)
    assert bound.mean() < 0.01, f"{bound.sum()} of {len(P)} inside points fell back to the bound"


def test_capsules_union_beats_min_sdf_at_joints(device):
    """At the Y's carina the min-SDF underestimates depth; the query gives the boundary distance."""
    q, L = _query("y", device)
    # straight below the carina (where the daughters' inner walls meet), inside the lumen
    pts = OFFSET + np.array([[0.0, 0.0, 10.0 + z] for z in (0.8, 1.1, 1.4, 1.7)])
    fmin, _, _ = _union_min_sdf(pts, L)
    res = q.query(pts)
    W = _dense_wall(L, SAMPLE_H)
    from scipy.spatial import cKDTree

    dref = cKDTree(W).query(pts)[0]
    assert np.all(res.status == STATUS_EXACT)
    assert np.all(-res.distance <= dref * (1 + CREASE_REL) + ATOL_MM) and np.all(-res.distance >= dref - SAMPLE_H)
    assert np.all(-res.distance > -fmin + 0.05)  # strictly deeper than the min-SDF says


def test_capsules_signs_at_ends_caps_thin_and_far(device):
    q, L = _query("straight", device)
    o = OFFSET
    pts = o + np.array([
        [-0.5, 0, 0],  # inside the start cap
        [-1.0 - 1e-3, 0, 0],  # just beyond the start cap
        [20.9, 0, 0],  # inside the end cap
        [21.5, 0, 0],  # beyond the end cap
        [10, 0.999, 0],  # inside, near the wall at a joint
        [10, 1.001, 0],  # outside, near the wall at a joint
        [10, 0, 0],  # on the axis at a joint
        [10, 500, 0],  # far away
    ])
    res = q.query(pts)
    expect = np.array([-0.5, 1e-3, -0.1, 0.5, -1e-3, 1e-3, -1.0, 499.0])
    np.testing.assert_allclose(res.distance, expect, atol=ATOL_MM)
    assert np.all(res.status == STATUS_EXACT)
    np.testing.assert_allclose(res.normal[[0, 1]], [[-1, 0, 0], [-1, 0, 0]], atol=NORMAL_ATOL)
    np.testing.assert_allclose(res.normal[[4, 5, 7]], [[0, 1, 0]] * 3, atol=NORMAL_ATOL)
    np.testing.assert_allclose(res.arclength[[0, 2, 4]], [0.0, 20.0, 10.0], atol=ATOL_MM * 10)
    # thin vessel (r = 0.08 mm): axis inside, just outside the wall outside
    q2, L2 = _query("thin", device)
    j = np.arange(len(L2["lumen_p0"]))
    mid = 0.5 * (L2["lumen_p0"] + L2["lumen_p1"])
    res2 = q2.query(mid)
    assert np.all(res2.distance < 0) and np.all(res2.status == STATUS_EXACT)
    axis = L2["lumen_p1"] - L2["lumen_p0"]
    side = np.cross(axis, [0, 0, 1.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    for off, sign in ((0.0799, -1), (0.0801, 1)):
        res3 = q2.query(mid + off * side)
        fm = _union_min_sdf(mid + off * side, L2)[0]
        assert np.all(np.sign(res3.distance) == np.sign(fm)) and np.all(np.sign(fm) == sign), j


# ----------------------------------------------------------------------------- tests: warm, NaN, units
@pytest.mark.parametrize("geometry", ["capsules", "mesh"])
def test_warm_equals_cold(device, geometry):
    q = _mesh_query("y", device)
    L = q._lumen
    rng = np.random.default_rng(3)
    P = np.concatenate([_near_points(L, 4000, rng, 0.6), _bbox_points(L, 1000, rng)])
    out = q.allocate(len(P))
    pts = wp.array(P.astype(np.float32), dtype=wp.vec3, device=q.device)
    q.query_into(pts, out=out, geometry=geometry)
    for step in range(3):
        P = P + rng.normal(scale=0.05, size=P.shape)  # guidewire-like motion
        pts = wp.array(P.astype(np.float32), dtype=wp.vec3, device=q.device)
        q.query_into(pts, out=out, geometry=geometry, warm=True)
        warm = out.numpy()
        cold = q.query_into(pts, out=q.allocate(len(P)), geometry=geometry).numpy()
        for k, v in cold.arrays().items():
            np.testing.assert_array_equal(getattr(warm, k), v, err_msg=f"{geometry} step {step}: {k}")
    # the allocating call's warm start agrees too
    r1 = q.query(P, geometry=geometry)
    r2 = q.query(P + 0.01, geometry=geometry, warm_from=r1)
    r3 = q.query(P + 0.01, geometry=geometry)
    for k, v in r3.arrays().items():
        np.testing.assert_array_equal(getattr(r2, k), v, err_msg=k)


@pytest.mark.parametrize("geometry", ["capsules", "mesh"])
def test_nan_and_absurd_points(device, geometry):
    q = _mesh_query("y", device)
    o = OFFSET
    P = np.array([[np.nan, 0, 0], o + [0, 0, 5], [np.inf, 1, 1], [0, -np.inf, 0], o + [2e7, 0, 0],
                  [1e300, 0, 0], o + [0, 0, 5]])
    res = q.query(P, geometry=geometry)
    np.testing.assert_array_equal(res.status, [STATUS_INVALID, STATUS_EXACT, STATUS_INVALID, STATUS_INVALID,
                                               STATUS_FAR, STATUS_FAR, STATUS_EXACT])
    bad = res.status != STATUS_EXACT
    assert np.all(np.isnan(res.distance[[0, 2, 3]]))
    assert np.all(np.isposinf(res.distance[[4, 5]]))
    assert np.all(np.isnan(res.closest[bad])) and np.all(np.isnan(res.normal[bad]))
    assert np.all(res.branch[bad] == -1) and np.all(res.segment[bad] == -1) and np.all(res.index[bad] == -1)
    assert np.all(np.isnan(res.arclength[bad]))
    assert res.distance[1] < 0 and res.distance[1] == res.distance[6]


@pytest.mark.parametrize("geometry", ["capsules", "mesh"])
def test_units_metres_and_query_into(device, geometry):
    q = _mesh_query("y", device)
    L = q._lumen
    rng = np.random.default_rng(4)
    P = _near_points(L, 2000, rng, 0.5)
    mm = q.query(P, geometry=geometry)
    m = q.query(P / 1000.0, geometry=geometry, units="m")
    np.testing.assert_allclose(m.distance * 1000, mm.distance, atol=ATOL_MM)
    np.testing.assert_allclose(m.closest * 1000, mm.closest, atol=ATOL_MM)
    np.testing.assert_allclose(m.normal, mm.normal, atol=NORMAL_ATOL)
    np.testing.assert_array_equal(m.branch, mm.branch)
    # the allocation-free twin, points in metres on the device
    out = q.allocate(len(P))
    pts = wp.array((P / 1000.0).astype(np.float32), dtype=wp.vec3, device=q.device)
    r = q.query_into(pts, out=out, geometry=geometry, units="m").numpy()
    # float32 input in metres (ulp ~ 1.5e-5 mm at 150 mm) -> a little looser
    np.testing.assert_allclose(r.distance * 1000, mm.distance, atol=5 * ATOL_MM)
    # the wall point is |distance| away; it is the same one except where several are equally
    # near (a point on a medial surface jumps between them under float32 input rounding)
    np.testing.assert_allclose(np.linalg.norm(P - r.closest * 1000, axis=1), np.abs(mm.distance), atol=5 * ATOL_MM)
    same = np.all(np.abs(r.closest * 1000 - mm.closest) <= 5 * ATOL_MM, axis=1)
    assert same.mean() > 0.99, same.mean()
    assert np.mean(r.branch == mm.branch) > 0.99


# ----------------------------------------------------------------------------- tests: mesh
def _capsule_union_mesh(L, voxel):
    """Marching-cubes surface of the capsule union (outward, watertight)."""
    from skimage.measure import marching_cubes

    lo = np.minimum(L["lumen_p0"], L["lumen_p1"]).min(0) - 2.5
    hi = np.maximum(L["lumen_p0"], L["lumen_p1"]).max(0) + 2.5
    n = np.ceil((hi - lo) / voxel).astype(int) + 1
    ax = [lo[i] + voxel * np.arange(n[i]) for i in range(3)]
    G = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    f = np.full(len(G), np.inf)
    for j in range(len(L["lumen_p0"])):
        f = np.minimum(f, _rc_sdf(G, L["lumen_p0"][j], L["lumen_p1"][j], L["lumen_r0"][j], L["lumen_r1"][j]))
    v, faces, _, _ = marching_cubes(f.reshape(n), 0.0, spacing=(voxel,) * 3)
    v = v + lo
    faces = faces[:, [0, 2, 1]] if _signed_volume(v, faces) < 0 else faces
    _, jmin, _ = _union_min_sdf(v[faces].mean(1), L)
    return v, faces, L["lumen_branch"][jmin]


def _signed_volume(v, f):
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6)


_MCACHE = {}


def _mesh_query(name, device):
    if (name, device) not in _MCACHE:
        L = SCENES[name]()
        v, f, fb = _capsule_union_mesh(L, 0.25)
        _MCACHE[(name, device)] = VesselQuery.from_arrays(**L, surface_vertices=v, surface_faces=f,
                                                          surface_face_branch=fb, device=device)
    return _MCACHE[(name, device)]


def _igl_check(q, P):
    igl = pytest.importorskip("igl")

    v, f, _ = q._surface
    res = q.query(P, geometry="mesh")
    S, _, C, _ = igl.signed_distance(P, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    sq, _, _ = igl.point_mesh_squared_distance(P, v, f)
    np.testing.assert_allclose(np.abs(res.distance), np.sqrt(sq), atol=MESH_ATOL_MM)
    np.testing.assert_allclose(res.distance, S, atol=MESH_ATOL_MM)
    # the wall point lies on the mesh, |p - closest| == |distance|, and it is libigl's
    # wherever the nearest point is unique (near the medial axis several are equally near)
    on, _, _ = igl.point_mesh_squared_distance(res.closest, v, f)
    np.testing.assert_allclose(np.sqrt(on), 0.0, atol=MESH_ATOL_MM)
    np.testing.assert_allclose(np.linalg.norm(P - res.closest, axis=1), np.abs(res.distance), atol=MESH_ATOL_MM)
    same = np.all(np.abs(res.closest - C) <= MESH_ATOL_MM, axis=1)
    assert same.mean() > 0.99, same.mean()
    # the reported face is a nearest one
    k = np.arange(0, len(P), max(1, len(P) // 300))
    dface = np.array([igl.point_simplex_squared_distance(P[i], v, f, int(res.index[i]))[0] for i in k])
    np.testing.assert_allclose(np.sqrt(dface), np.sqrt(sq[k]), atol=MESH_ATOL_MM)
    return res, S


@pytest.mark.parametrize("shape", ["capsule", "sphere"])
def test_mesh_primitives_match_libigl(device, shape):
    trimesh = pytest.importorskip("trimesh")

    if shape == "capsule":
        m = trimesh.creation.capsule(height=12.0, radius=2.0, count=[48, 48])
    else:
        m = trimesh.creation.icosphere(subdivisions=4, radius=5.0)
    v = np.asarray(m.vertices) + OFFSET
    f = np.asarray(m.faces)
    q = VesselQuery.from_arrays(surface_vertices=v, surface_faces=f, device=device)
    rng = np.random.default_rng(5)
    P = OFFSET + rng.uniform(-9, 9, (4000, 3))
    res, S = _igl_check(q, P)
    assert np.all(res.status == STATUS_EXACT)
    assert np.all(res.branch == -1) and np.all(res.segment == -1)
    # normals: unit, pointing from the wall to p outside and from p to the wall inside
    np.testing.assert_allclose(np.linalg.norm(res.normal, axis=1), 1.0, atol=NORMAL_ATOL)
    ok = np.abs(res.distance) > 1e-2
    np.testing.assert_allclose(res.normal[ok], (P[ok] - res.closest[ok]) / res.distance[ok, None], atol=NORMAL_ATOL)


def test_mesh_of_capsule_union_matches_libigl_and_capsules(device):
    q = _mesh_query("y", device)
    L = q._lumen
    rng = np.random.default_rng(6)
    P = np.concatenate([_near_points(L, 3000, rng, 0.6), _bbox_points(L, 2000, rng)])
    res, S = _igl_check(q, P)
    # the surface approximates the capsule union (voxel 0.25 mm): same sign away from the wall
    fmin = _union_min_sdf(P, L)[0]
    clear = np.abs(fmin) > 0.2
    assert np.mean(np.sign(res.distance[clear]) == np.sign(fmin[clear])) == 1.0
    # branch and arc length follow the lumen segment nearest the face
    assert np.all(res.branch >= 0) and np.all(res.segment >= 0)
    cap = q.query(P)
    near = np.abs(fmin) < 0.3
    assert np.mean(res.branch[near] == cap.branch[near]) > 0.95
    assert np.median(np.abs(res.arclength[near] - cap.arclength[near])[res.branch[near] == cap.branch[near]]) < 0.3


def test_mesh_inward_normals_are_flipped(device):
    trimesh = pytest.importorskip("trimesh")

    m = trimesh.creation.icosphere(subdivisions=3, radius=3.0)
    v = np.asarray(m.vertices) + OFFSET
    q = VesselQuery.from_arrays(surface_vertices=v, surface_faces=np.asarray(m.faces)[:, ::-1], device=device)
    res = q.query(OFFSET[None] + [[0.5, 0.3, 0.2], [0, 0, 5]], geometry="mesh")
    assert q.report["mesh_flipped"]
    np.testing.assert_allclose(res.distance, [-3 + np.sqrt(0.38), 2], atol=0.05)


# ----------------------------------------------------------------------------- tests: constructors, CLI
def _write_scene(tmp_path, name="y"):
    q = _mesh_query(name, "cpu")
    v, f, fb = q._surface
    L = q._lumen
    d = tmp_path / "scene"
    d.mkdir()
    np.savez(d / "vessel.npz", **L, surface_vertices=v, surface_faces=f, surface_face_branch=fb)
    return d


def test_from_scene_and_from_graph_surface(tmp_path, device):
    d = _write_scene(tmp_path)
    q = VesselQuery.from_scene(d, device=device)
    assert q.geometries == ("capsules", "mesh")
    ref = _mesh_query("y", "cpu")
    rng = np.random.default_rng(7)
    P = _near_points(ref._lumen, 500, rng, 0.5)
    # another device (CUDA against the CPU): float32 rounding of coordinates 150 mm from the
    # origin (ulp 1.5e-5 mm) differs between the two compilers by several ulps (1.0e-4 mm seen with Warp 1.20.1)
    atol = ATOL_MM if device == "cpu" else 8 * np.finfo(np.float32).eps * float(np.abs(P).max())
    for g in ("capsules", "mesh"):
        a, b = q.query(P, geometry=g), ref.query(P, geometry=g)
        np.testing.assert_allclose(a.distance, b.distance, atol=atol)
    # graph + surface tuple
    from recon.graph import VascularGraph

    g = VascularGraph()
    pts = OFFSET + np.stack([np.linspace(0, 10, 6), np.zeros(6), np.zeros(6)], 1)
    pts = np.vstack([pts[:3], pts[2:3], pts[3:]])  # a duplicate sample (zero-length segment)
    a, b = g.add_node(pts[0]), g.add_node(pts[-1])
    g.add_branch(a, b, pts, 1.0, branch_id=7)
    lum = lumen_from_graph(g)
    assert len(lum["lumen_p0"]) == 5 and np.all(lum["lumen_branch"] == 7)
    np.testing.assert_array_equal(lum["lumen_segment"], np.arange(5))
    qg = VesselQuery.from_graph_surface(g, device=device)
    r = qg.query(OFFSET[None] + [[5.0, 0.5, 0.0], [5.0, 0.0, 3.0]])
    np.testing.assert_allclose(r.distance, [-0.5, 2.0], atol=ATOL_MM)
    np.testing.assert_array_equal(r.branch, [7, 7])
    np.testing.assert_allclose(r.arclength, [5.0, 5.0], atol=ATOL_MM * 10)


def test_bad_inputs_raise_input_error(tmp_path):
    L = scene_straight()
    with pytest.raises(InputError, match="lumen_r0"):
        VesselQuery.from_arrays(**{**L, "lumen_r0": -L["lumen_r0"]})
    with pytest.raises(InputError, match="lumen_p1"):
        VesselQuery.from_arrays(**{**L, "lumen_p1": L["lumen_p1"][:3]})
    with pytest.raises(InputError, match="NaN"):
        VesselQuery.from_arrays(**{**L, "lumen_p0": np.where(np.arange(8)[:, None] == 2, np.nan, L["lumen_p0"])})
    with pytest.raises(InputError, match="surface_faces"):
        VesselQuery.from_arrays(surface_vertices=np.zeros((3, 3)), surface_faces=[[0, 1, 5]])
    with pytest.raises(InputError, match="vessel.npz"):
        VesselQuery.from_scene(tmp_path)
    q = VesselQuery.from_arrays(**L)
    with pytest.raises(InputError, match="geometry"):
        q.query(np.zeros((2, 3)), geometry="mesh")
    with pytest.raises(InputError, match="geometry"):
        q.query(np.zeros((2, 3)), geometry="voxels")
    with pytest.raises(InputError, match="points"):
        q.query(np.zeros((2, 2)))
    with pytest.raises(InputError, match="units"):
        q.query(np.zeros((2, 3)), units="furlong")
    with pytest.raises(InputError, match="device"):
        VesselQuery.from_arrays(**L, device="tpu:3")
    assert len(q.query(np.zeros((0, 3)))) == 0


def test_cli_round_trip(tmp_path, capsys):
    from vascsim.cli import main

    d = _write_scene(tmp_path)
    ref = _mesh_query("y", "cpu")
    rng = np.random.default_rng(8)
    P = np.concatenate([_near_points(ref._lumen, 300, rng, 0.5), [[np.nan, 0, 0]]])
    np.save(tmp_path / "pts.npy", P)
    np.save(tmp_path / "pts_m.npy", P / 1000)
    for geometry in ("capsules", "mesh"):
        out = tmp_path / f"res_{geometry}.npz"
        assert main(["query", str(d), str(tmp_path / "pts.npy"), "--out", str(out), "--geometry", geometry]) == 0
        z = np.load(out)
        want = ref.query(P, geometry=geometry)
        for k in ("distance", "closest", "normal", "branch", "segment", "arclength"):
            np.testing.assert_array_equal(z[k], getattr(want, k), err_msg=k)
    out = tmp_path / "res_m.npz"
    assert main(["query", str(d), str(tmp_path / "pts_m.npy"), "--out", str(out), "--units", "m"]) == 0
    z = np.load(out)
    np.testing.assert_allclose(z["distance"][:-1] * 1000, ref.query(P).distance[:-1], atol=5 * ATOL_MM)
    capsys.readouterr()
    # one-line errors, exit code 2
    np.save(tmp_path / "bad.npy", np.zeros((4, 2)))
    cases = [
        [str(d), str(tmp_path / "bad.npy"), "--out", str(tmp_path / "x.npz")],
        [str(d), str(tmp_path / "missing.npy"), "--out", str(tmp_path / "x.npz")],
        [str(tmp_path / "nowhere"), str(tmp_path / "pts.npy"), "--out", str(tmp_path / "x.npz")],
        [str(d), str(tmp_path / "pts.npy"), "--out", str(tmp_path / "x.txt")],
        [str(d), str(tmp_path / "pts.npy"), "--out", str(tmp_path / "x.npz"), "--device", "cuda:9"],
    ]
    for argv in cases:
        assert main(["query", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("vascsim query: error:"), err
    assert not (tmp_path / "x.npz").exists()
