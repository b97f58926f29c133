"""Point-to-vessel distance queries on the CPU or a CUDA GPU (NVIDIA Warp).

Modules: ``_types`` (answers, buffers, status codes), ``_lumen`` (the geometry on the host),
``_query`` (:class:`VesselQuery`), ``_band`` (the narrow band's candidate lists) and ``_kernels``
(the Warp kernels, their arguments grouped in ``wp.struct``s).

One question, asked millions of times a second by the guidewire harness: how far is
this point from the vessel wall, on which side, in which direction, near which
branch. :class:`VesselQuery` answers it for batches of points over one of two
geometries of the same vessel:

``geometry="capsules"``
    The union of the lumen round cones of ``vessel.npz`` (one per pair of
    consecutive cross-sections: spheres ``(p0, r0)`` and ``(p1, r1)`` and their
    convex hull; ``r0 == r1`` is a capsule), searched through a ``wp.Bvh`` over the
    primitives' boxes. Semantics of the signed distance ``d`` of a point ``p``:

    * outside the union (and on it): ``d`` is the exact distance to the union
      (``min_j sdf_j(p)``), ``closest`` the exact nearest point, ``normal`` the
      unit gradient of ``d``;
    * inside: ``-d`` is the distance to the union's *boundary* (not the min-SDF, which
      underestimates the depth wherever primitives overlap), found as follows. The depth is at
      least ``D_lo = -min_j sdf_j(p)``, and exactly that when the deepest primitive's wall
      point is not covered by another primitive (the common case; exact). Otherwise the
      nearest wall point lies on a crease where two primitive surfaces meet, or at a corner
      where such a crease enters a third: every uncovered crease/corner point is a wall point,
      so its distance bounds the depth from above. The creases of the deepest primitive with
      the primitives covering its wall point are searched first and accepted when within
      ``1e-3 * D_lo + 4 tol`` of ``D_lo`` (so within that of the truth); else all pairs of
      nearby primitives are searched in order of their lower bound ``max(|sdf_a|, |sdf_b|)``
      (at most 48 crease solves; each solve is a local descent along the crease). Both give
      ``status == STATUS_EXACT``. When neither certifies an answer the result is the
      conservative min-SDF bound ``d = -D_lo`` (``|d| <= true depth`` always), with
      ``status == STATUS_BOUND``; ``closest`` is then the deepest primitive's wall point
      and may lie inside the lumen. The tests compare against dense wall samples certified
      outside every other primitive: no exact answer is deeper than the sampled truth by
      more than the stated tolerance, and bound answers are rare (< 1% of inside points).
    * "covered" uses a tolerance ``tol`` (16 float32 ulps of the scene's half-size,
      :attr:`VesselQuery.tol_mm`, 2e-5 to 2e-4 mm): coincident walls of consecutive
      segments do not count as covering each other.

``geometry="mesh"``
    The triangulated smooth surface (``surface_vertices``/``surface_faces``, outward;
    a mesh whose signed volume is negative is flipped), through ``wp.Mesh`` and
    ``wp.mesh_query_point_no_sign``, signed by the angle-weighted pseudo-normal of the
    closest feature (face, edge or vertex; precomputed, Baerentzen & Aanaes 2005), right
    for a watertight, non self-intersecting surface; ``mesh_sign="winding"`` uses
    ``wp.mesh_query_point_sign_winding_number`` instead. ``normal`` is ``(p - closest) / d`` (the face normal
    for points within ``tol`` of the wall); ``branch`` is the closest face's
    ``surface_face_branch``; ``segment``/``arclength`` come from the lumen segment of
    that branch nearest to the face (``-1``/NaN without lumen arrays).

Narrow band (``band=True``, the default): for batches of ``band_min_points`` points or more,
points within ``band_mm`` of the wall are answered through per-cell candidate lists
(:mod:`vascsim.query._band`: a cell lookup and a few candidates, sorted so the loop stops
early) instead of a BVH traversal; the others (off the band, inside on a crease, a cell whose
truncated list cannot certify the answer) go on to the BVH kernel in a second launch over the
points left. Exact by construction, the same semantics as above; ``band=False`` forces the
BVH path everywhere.

Results: ``distance`` (signed, negative inside the lumen), ``closest`` (wall point),
``normal`` (outward wall normal, unit), ``branch``, ``segment`` (``lumen_branch`` and
``lumen_segment`` of the answering primitive), ``arclength`` (along the branch),
``status`` and ``index`` (answering primitive row, or mesh face). Units are mm by
default, metres with ``units="m"`` (MuJoCo scene coordinates); every length in and
out is in that unit.

Points that cannot be answered get a documented answer, never an exception:
a NaN/infinite coordinate gives ``distance = NaN``, ``closest = normal = NaN``,
``branch = segment = index = -1``, ``arclength = NaN``, ``status = STATUS_INVALID``;
a coordinate further than ``max_coord_mm`` (default 1e6 mm) from the scene centre
gives ``distance = +inf`` and otherwise the same, with ``status = STATUS_FAR``.

Warm start (``warm=True``): each point's previous answer (``out.closest`` and
``out.status`` as the last call left them) bounds the new search radius, since the
old wall point is still a wall point; answers are identical to the cold query.
"""

from ._lumen import _triangulate, lumen_from_graph, lumen_from_sections  # noqa: F401 (_triangulate: tools)
from ._query import VesselQuery
from ._types import (GEOMETRIES, STATUS_BOUND, STATUS_EXACT, STATUS_FAR, STATUS_INVALID, QueryBuffers,  # noqa: F401
                     QueryResult, _wp)  # (_wp: Warp, imported and initialised once, for the harness)

__all__ = [
    "VesselQuery",
    "QueryResult",
    "QueryBuffers",
    "GEOMETRIES",
    "STATUS_INVALID",
    "STATUS_EXACT",
    "STATUS_BOUND",
    "STATUS_FAR",
    "lumen_from_graph",
    "lumen_from_sections",
]
