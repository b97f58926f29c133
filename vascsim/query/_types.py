"""What a query answers (:class:`QueryResult`), the device buffers it fills
(:class:`QueryBuffers`), the status codes and the small helpers every part of
:mod:`vascsim.query` shares."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GEOMETRIES = ("capsules", "mesh")
STATUS_INVALID, STATUS_EXACT, STATUS_BOUND, STATUS_FAR = 0, 1, 2, 3

_LUMEN_KEYS = ("lumen_p0", "lumen_p1", "lumen_r0", "lumen_r1", "lumen_branch", "lumen_segment",
               "lumen_s0", "lumen_s1")
_SURFACE_KEYS = ("surface_vertices", "surface_faces", "surface_face_branch")
_F32_EPS = float(np.finfo(np.float32).eps)


def _wp():
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return wp


def _to_mm(units) -> float:
    from recon.units import to_mm_factor

    return to_mm_factor(units)


@dataclass
class QueryResult:
    """Answers for ``n`` points, as NumPy arrays in ``units``.

    Attributes
    ----------
    distance : (n,) float64
        Signed distance to the wall, negative inside the lumen (see module docs).
    closest : (n, 3) float64
        Nearest wall point.
    normal : (n, 3) float64
        Outward unit wall normal (gradient of ``distance``).
    branch, segment : (n,) int32
        Branch id and segment index of the answering primitive/face (-1: none).
    arclength : (n,) float64
        Arc length along ``branch`` of the closest point's cross-section.
    status : (n,) int32
        ``STATUS_EXACT``, ``STATUS_BOUND``, ``STATUS_INVALID`` or ``STATUS_FAR``.
    index : (n,) int32
        Answering lumen primitive row (capsules) or surface face (mesh), -1: none.
    """

    distance: np.ndarray
    closest: np.ndarray
    normal: np.ndarray
    branch: np.ndarray
    segment: np.ndarray
    arclength: np.ndarray
    status: np.ndarray
    index: np.ndarray
    geometry: str = "capsules"
    units: str = "mm"

    def __len__(self) -> int:
        return len(self.distance)

    def arrays(self) -> dict:
        """The result arrays by name (for ``np.savez``)."""
        return {k: getattr(self, k) for k in ("distance", "closest", "normal", "branch", "segment",
                                              "arclength", "status", "index")}


class QueryBuffers:
    """Preallocated Warp output arrays for :meth:`VesselQuery.query_into` (``n`` points).

    ``distance (n,) float32``, ``closest (n,) vec3``, ``normal (n,) vec3``,
    ``branch``, ``segment``, ``index``, ``status`` ``(n,) int32``, ``arclength (n,) float32``,
    all on ``device``, in the unit of the query that fills them. ``closest`` and
    ``status`` double as the warm-start state.
    """

    def __init__(self, n: int, device):
        wp = _wp()
        n = int(n)
        self.n = n
        self.device = device
        self.distance = wp.zeros(n, dtype=wp.float32, device=device)
        self.closest = wp.zeros(n, dtype=wp.vec3, device=device)
        self.normal = wp.zeros(n, dtype=wp.vec3, device=device)
        self.branch = wp.zeros(n, dtype=wp.int32, device=device)
        self.segment = wp.zeros(n, dtype=wp.int32, device=device)
        self.index = wp.zeros(n, dtype=wp.int32, device=device)
        self.arclength = wp.zeros(n, dtype=wp.float32, device=device)
        self.status = wp.zeros(n, dtype=wp.int32, device=device)
        self._sort_keys = None
        self._sort_vals = None
        self._pend_list = None
        self._pend_count = None

    def _pend_scratch(self, chunks: int):
        """Points left to the BVH kernel by the band kernel (n int32) and per-chunk counts."""
        wp = _wp()
        if self._pend_list is None:
            self._pend_list = wp.zeros(max(self.n, 1), dtype=wp.int32, device=self.device)
        if self._pend_count is None or len(self._pend_count) < chunks:
            self._pend_count = wp.zeros(chunks, dtype=wp.int32, device=self.device)
        return self._pend_list, self._pend_count

    def _sort_scratch(self):
        """Morton keys and point order (2n int32 each, made on first use)."""
        wp = _wp()
        if self._sort_keys is None:
            self._sort_keys = wp.zeros(2 * self.n, dtype=wp.int32, device=self.device)
            self._sort_vals = wp.zeros(2 * self.n, dtype=wp.int32, device=self.device)
        return self._sort_keys, self._sort_vals

    def _fields(self):
        return (self.distance, self.closest, self.normal, self.branch, self.segment, self.index,
                self.arclength, self.status)

    def _answers(self):
        """These arrays as the kernels' :class:`vascsim.query._kernels.Answers` (made once)."""
        a = getattr(self, "_answers_struct", None)
        if a is None:
            from . import _kernels as K

            a = K.Answers()
            for name in ("distance", "closest", "normal", "branch", "segment", "index", "arclength", "status"):
                setattr(a, name, getattr(self, name))
            self._answers_struct = a
        return a

    def slice(self, lo: int, hi: int) -> "QueryBuffers":
        """A view of points ``lo:hi`` (no copy)."""
        v = object.__new__(QueryBuffers)
        v.n, v.device = hi - lo, self.device
        v._sort_keys = v._sort_vals = None
        v._pend_list = v._pend_count = None
        for name in ("distance", "closest", "normal", "branch", "segment", "index", "arclength", "status"):
            setattr(v, name, getattr(self, name)[lo:hi])
        return v

    def numpy(self, *, geometry: str = "capsules", units: str = "mm") -> QueryResult:
        """Copy to the host as a :class:`QueryResult` (synchronises the device)."""
        return QueryResult(
            distance=self.distance.numpy().astype(np.float64),
            closest=self.closest.numpy().astype(np.float64),
            normal=self.normal.numpy().astype(np.float64),
            branch=self.branch.numpy(), segment=self.segment.numpy(),
            arclength=self.arclength.numpy().astype(np.float64),
            status=self.status.numpy(), index=self.index.numpy(),
            geometry=geometry, units=units)
