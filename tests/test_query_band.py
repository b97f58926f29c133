"""Narrow-band candidate lists (vascsim.query._band): the band path answers as the BVH path and
as brute force, on every device; truncated lists and the small-batch path stay exact.

The band path is exact by construction (vascsim.query._band docs); here it is compared with
``VesselQuery(band=False)`` (the BVH path, itself checked against brute force in test_query.py)
and with the NumPy references of test_query.py. Tolerances: ATOL_MM (float32 on coordinates of a
few hundred mm); the wall point and face may differ only where several are equally near.
"""

from __future__ import annotations

import numpy as np
import pytest

wp = pytest.importorskip("warp")

from test_query import (  # noqa: E402
    ATOL_MM,
    MESH_ATOL_MM,
    SCENES,
    _bbox_points,
    _capsule_union_mesh,
    _near_points,
    _scale,
    _union_min_sdf,
)
from vascsim.query import STATUS_BOUND, STATUS_EXACT, VesselQuery  # noqa: E402


_CACHE = {}


def _pair(name, device, mesh=False, **kw):
    """(band query, BVH-only query, lumen arrays) for a synthetic scene."""
    key = (name, device, mesh, tuple(sorted(kw.items())))
    if key not in _CACHE:
        L = SCENES[name]()
        extra = {}
        if mesh:
            v, f, fb = _capsule_union_mesh(L, 0.25)
            extra = dict(surface_vertices=v, surface_faces=f, surface_face_branch=fb)
        qb = VesselQuery.from_arrays(**L, **extra, device=device, **kw)
        qv = VesselQuery.from_arrays(**L, **extra, device=device, band=False)
        _CACHE[key] = (qb, qv, L)
    return _CACHE[key]


def _points(L, rng, n_near=6000, n_box=3000):
    return np.concatenate([_near_points(L, n_near, rng, 0.5), _bbox_points(L, n_box, rng, pad=2 * _scale(L))])


def _pending(q, P, geometry):
    """(q.query(P) answers, number of the points that the band left to the BVH kernel)."""
    out = q.allocate(len(P))
    pts = wp.array(P.astype(np.float32), dtype=wp.vec3, device=q.device)
    q.query_into(pts, out=out, geometry=geometry)
    return q.query(P, geometry=geometry), int(out._pend_count.numpy().sum())


ULPS_MM = 1e-6      # a few float32 ulps of a distance of about a millimetre


def _same_primitive_answers(r, ref):
    """The same primitive's answer, to the last few bits: distances within ULPS_MM, the same
    primitive except at ties (two primitives equally near, to those bits), the same closest point
    where the primitive is the same."""
    np.testing.assert_allclose(r.distance, ref.distance, rtol=0, atol=ULPS_MM)
    same = r.index == ref.index
    assert same.mean() > 0.995, same.mean()
    np.testing.assert_allclose(r.closest[same], ref.closest[same], rtol=0, atol=10 * ULPS_MM)


def _same_answers(r, ref, P, *, atol):
    np.testing.assert_array_equal(r.status, ref.status)
    np.testing.assert_allclose(r.distance, ref.distance, atol=atol)
    # the wall point is |distance| away from p; it is the BVH path's one unless equally near ones tie
    np.testing.assert_allclose(np.linalg.norm(P - r.closest, axis=1), np.abs(r.distance), atol=atol)
    same = np.all(np.abs(r.closest - ref.closest) <= atol, axis=1)
    assert same.mean() > 0.99, same.mean()
    # normal = (p - closest) / d: differs by at most |closest change| * 2 / d
    far = same & (np.abs(ref.distance) > 1e-2)
    dc = np.linalg.norm(r.closest - ref.closest, axis=1)[far]
    dn = np.linalg.norm(r.normal - ref.normal, axis=1)[far]
    assert np.all(dn <= 1e-3 + 2 * dc / np.abs(ref.distance[far])), float(np.max(dn))
    assert np.mean(r.branch == ref.branch) > 0.99


@pytest.mark.parametrize("name", list(SCENES))
def test_band_capsules_equal_bvh_and_brute_force(device, name):
    qb, qv, L = _pair(name, device)
    rng = np.random.default_rng(11)
    P = _points(L, rng)
    res, pending = _pending(qb, P, "capsules")
    assert "band_capsules" in qb.report and qb.report["band_capsules"]["cells"] > 0
    # most near-wall points are answered by the band (the rest: bbox points off the band, creases)
    assert pending < 0.5 * len(P), pending
    ref = qv.query(P, geometry="capsules")
    # the band answers a point as the BVH path does: the same primitive, the same float32 math
    # up to the compiler's contraction of it (Warp 1.20's CUDA code differs from the BVH kernel's
    # in the last bit of 0.2 % of the points; Warp 1.19's was bit-identical)
    np.testing.assert_array_equal(res.status, ref.status)
    _same_primitive_answers(res, ref)
    # and brute force outside the union
    fmin, _, _ = _union_min_sdf(P, L)
    out = fmin >= 0
    np.testing.assert_allclose(res.distance[out], fmin[out], atol=ATOL_MM)


@pytest.mark.parametrize("name", ["y", "tapered", "thin"])
def test_band_capsules_truncated_lists_stay_exact(device, name):
    """Lists cut to 2 candidates: the left-out bound sends uncertain points to the BVH path."""
    qb, qv, L = _pair(name, device, band_max_list=2)
    rng = np.random.default_rng(12)
    P = _points(L, rng)
    res, pending = _pending(qb, P, "capsules")
    assert qb.report["band_capsules"]["truncated"] > 0
    ref = qv.query(P, geometry="capsules")
    _same_primitive_answers(res, ref)


@pytest.mark.parametrize("name", ["y", "ring", "tapered"])
@pytest.mark.parametrize("cap", [16, 3])
def test_band_mesh_equals_bvh_and_libigl(device, name, cap):
    igl = pytest.importorskip("igl")

    qb, qv, L = _pair(name, device, mesh=True, band_max_list=cap)
    rng = np.random.default_rng(13)
    P = _points(L, rng)
    res, pending = _pending(qb, P, "mesh")
    assert qb.report["band_mesh"]["cells"] > 0
    assert pending < len(P)
    ref = qv.query(P, geometry="mesh")
    _same_answers(res, ref, P, atol=MESH_ATOL_MM)
    v, f, _ = qb._surface
    S, _, _, _ = igl.signed_distance(P, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    np.testing.assert_allclose(np.abs(res.distance), np.abs(S), atol=MESH_ATOL_MM)
    # the sign is libigl's pseudonormal sign wherever libigl's winding number agrees with it
    # (a few points where the nearest feature is ambiguous in float get opposite pseudonormal signs)
    Sw, _, _, _ = igl.signed_distance(P, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER)
    sure = np.sign(S) == np.sign(Sw)
    assert sure.mean() > 0.999
    np.testing.assert_allclose(res.distance[sure], S[sure], atol=MESH_ATOL_MM)
    # the reported face is a nearest one
    k = np.arange(0, len(P), 37)
    dface = np.array([igl.point_simplex_squared_distance(P[i], v, f, int(res.index[i]))[0] for i in k])
    np.testing.assert_allclose(np.sqrt(dface), np.abs(S[k]), atol=MESH_ATOL_MM)


@pytest.mark.parametrize("geometry", ["capsules", "mesh"])
def test_band_warm_equals_cold_and_units(device, geometry):
    qb, _, L = _pair("y", device, mesh=True)
    rng = np.random.default_rng(14)
    P = _points(L, rng)
    out = qb.allocate(len(P))
    pts = wp.array(P.astype(np.float32), dtype=wp.vec3, device=qb.device)
    qb.query_into(pts, out=out, geometry=geometry)
    P = P + rng.normal(scale=0.05, size=P.shape)
    pts = wp.array(P.astype(np.float32), dtype=wp.vec3, device=qb.device)
    qb.query_into(pts, out=out, geometry=geometry, warm=True)
    warm = out.numpy()
    cold = qb.query_into(pts, out=qb.allocate(len(P)), geometry=geometry).numpy()
    for k, v in cold.arrays().items():
        np.testing.assert_array_equal(getattr(warm, k), v, err_msg=k)
    m = qb.query(P / 1000.0, geometry=geometry, units="m")
    np.testing.assert_allclose(m.distance * 1000.0, cold.distance, atol=5 * ATOL_MM)


def test_band_small_batches_take_the_single_launch_path():
    L = SCENES["y"]()
    q = VesselQuery.from_arrays(**L, band_min_points=4096)
    rng = np.random.default_rng(15)
    q.query(_near_points(L, 500, rng, 0.5))
    assert "band_capsules" not in q.report  # not built for a small batch
    q.query(_near_points(L, 5000, rng, 0.5))
    assert q.report["band_capsules"]["cells"] > 0


def test_band_nan_far_points(device):
    qb, _, L = _pair("y", device, mesh=True)
    rng = np.random.default_rng(16)
    P = _points(L, rng)
    far = np.setdiff1d(np.arange(1, len(P), 89), np.arange(0, len(P), 97))
    P[far] = 1e9
    P[::97] = np.nan
    for g in ("capsules", "mesh"):
        r = qb.query(P, geometry=g)
        assert np.all(np.isnan(r.distance[::97])) and np.all(np.isposinf(r.distance[far]))
        ok = np.isfinite(r.distance)
        assert np.all((r.status[ok] == STATUS_EXACT) | (r.status[ok] == STATUS_BOUND))
