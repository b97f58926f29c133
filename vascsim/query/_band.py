"""Narrow-band candidate lists for :class:`vascsim.query.VesselQuery` (built once per geometry).

A sparse grid of cubic cells of side ``h`` covers a band of half-width ``band_mm`` around the
vessel wall (the union of every wall the query has: capsules and mesh). Each cell with centre
``c`` and half-diagonal ``hd`` stores the candidates that can answer any point in it:

* capsules: every round cone ``k`` with ``f_k(c) <= |d(c)| + 2 hd`` (``f_k`` its signed
  distance, ``d`` the exact union answer at ``c``). For a point ``p`` of the cell
  (``r = |p - c| <= hd``) the nearest primitive has ``f_k(c) <= F(p) + r <= |d(c)| + 2 hd``,
  and a primitive covering the deepest primitive's wall point ``q`` (``|q - p| = -F(p) <=
  depth(p) <= |d(c)| + r``) has ``f_k(c) < |q - c| <= |d(c)| + 2 hd``: the list is complete
  for both steps. Inside points whose wall point is covered (a crease) go to the BVH kernel.
* mesh: every face within ``D(c) + 2 hd`` of ``c`` (``D`` the unsigned distance), a superset
  of the nearest faces of the cell's points.

Lists are sorted by that distance from ``c`` (``key``); distances are 1-Lipschitz, so a query
stops at the first candidate with ``key - |p - c| > best``. Each candidate also stores its
gradient at ``c``: a round cone's signed distance and a triangle's distance are convex, so
``key + grad . (p - c)`` bounds it from below and skips most candidates before the stop. The answer is exact by construction
(the tests compare it with brute force and with the BVH path). Lists keep the ``max_list``
candidates of smallest key; the smallest key left out (``cell_rest``) certifies an answer found
without reaching the list's end (``best < rest - |p - c|``), and a point it cannot certify takes
the BVH path. Cells where the centre's answer is not exact (``STATUS_BOUND``) get no list; points
outside the band take the BVH path too.

Layout (device arrays): the band's box is cut into blocks of 8^3 cells; ``block_table`` (dense
over the blocks, int32) holds a brick number or -1, and ``cell_range[brick * 512 + cell]`` the
``(start, count)`` of the cell's candidates in ``cand_idx`` (int32) / ``cand_key`` (float32).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

BLOCK = 8


@dataclass
class Band:
    """One geometry's band (device arrays plus what the launch needs)."""

    h: float
    lo: np.ndarray
    bdims: np.ndarray
    block_table: object
    cell_range: object
    cell_rest: object
    cand_idx: object
    cand_key: object
    cand_grad: object
    stats: dict = field(default_factory=dict)

    def struct(self):
        """The band as the kernels' :class:`vascsim.query._kernels.Band` (made once)."""
        b = getattr(self, "_struct", None)
        if b is None:
            import warp as wp

            from . import _kernels as K

            b = K.Band()
            b.lo = wp.vec3(*self.lo.astype(np.float32))
            b.h = float(self.h)
            b.bdims = wp.vec3i(*self.bdims.astype(np.int32))
            for name in ("block_table", "cell_range", "cell_rest", "cand_idx", "cand_key", "cand_grad"):
                setattr(b, name, getattr(self, name))
            self._struct = b
        return b


def _triangle_samples(t, h):
    """Points on triangles ``t`` (m, 3, 3) at most about ``h`` apart: the vertices of a regular
    subdivision of each face into k^2 similar triangles, ``k = ceil(longest edge / h)``."""
    e = np.linalg.norm(t[:, [1, 2, 0]] - t, axis=2).max(axis=1)
    k = np.clip(np.ceil(e / h).astype(np.int64), 1, 64)
    out = []
    for kk in np.unique(k):
        sel = t[k == kk]
        i, j = np.meshgrid(np.arange(kk + 1), np.arange(kk + 1), indexing="ij")
        m = (i + j) <= kk
        w1, w2 = i[m] / kk, j[m] / kk
        w0 = 1.0 - w1 - w2
        pts = (w0[None, :, None] * sel[:, None, 0] + w1[None, :, None] * sel[:, None, 1]
               + w2[None, :, None] * sel[:, None, 2])
        out.append(pts.reshape(-1, 3))
    return np.concatenate(out)


def wall_samples_local(q, h: float, geometry: str) -> tuple[np.ndarray, float]:
    """Points on the walls that bound the band of ``geometry`` (local frame, mm), about ``h``
    apart, and a distance ``gap`` such that every wall point lies within about ``gap`` of a
    sample (used only to pick the cells that get lists: a cell missed takes the BVH path).
    The mesh band follows the mesh; the capsule band follows the capsule union's wall (its
    uncovered wall samples) and, where the scene has one, the mesh too (the true wall, near
    which the guidewire's points lie even where the two differ)."""
    from ._lumen import _wall_samples
    from ._types import _wp
    from . import _kernels as K

    pts = []
    if q._surface is not None:
        v, f, _ = q._surface
        vl = v - q.origin_mm
        pts.append(np.unique(_triangle_samples(vl[f], h).astype(np.float32), axis=0).astype(np.float64))
    if geometry == "capsules":
        wp = _wp()
        X, _, _ = _wall_samples(q._prim_arrays(), h)
        c = q._caps
        xs = wp.array(X.astype(np.float32), dtype=wp.vec3, device=q.device)
        cov = wp.zeros(len(X), dtype=wp.int32, device=q.device)
        wp.launch(K.sample_cover_kernel, dim=len(X), device=q.device,
                  inputs=[c.bvh.id, c.arrays["prim_a"], c.arrays["prim_b"], c.arrays["prim_c"], xs, q.tol_mm],
                  outputs=[cov])
        pts.append(X[cov.numpy() == 0])
    return np.concatenate(pts), float(h)


def candidate_cells(S, gap, lo, h, bdims, band_mm, *, workers=1):
    """Integer coordinates (m, 3) of the cells whose centre may lie within ``band_mm`` of a wall:
    coarse-to-fine over blocks of 8^3 cells, keeping a box of side ``s`` while its centre is
    within ``band_mm + gap + s sqrt(3) / 2`` of a wall sample (k-d tree)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(S)
    g = np.stack(np.meshgrid(*[np.arange(int(d)) for d in bdims], indexing="ij"), -1).reshape(-1, 3)
    size = BLOCK * h
    kids = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(-1, 3)
    while True:
        centres = lo + size * (g + 0.5)
        lim = band_mm + gap + 0.5 * np.sqrt(3.0) * size
        d = tree.query(centres, k=1, distance_upper_bound=lim * 1.0001, workers=workers)[0]
        g = g[d <= lim]
        if size <= h * 1.0001:
            return g.astype(np.int64)
        g = (2 * g[:, None, :] + kids[None]).reshape(-1, 3)
        size *= 0.5


def build_band(q, geometry: str, *, cell_mm: float, band_mm: float, max_list: int) -> Band:
    """The band of ``geometry`` for query ``q`` (its BVH structures must be built)."""
    from ._types import STATUS_EXACT, _wp
    from . import _kernels as K

    wp = _wp()
    dev = q.device
    t0 = time.perf_counter()
    h = float(cell_mm)
    hd = 0.5 * np.sqrt(3.0) * h
    S, gap = wall_samples_local(q, h, geometry)
    pad = band_mm + gap + 2 * h
    lo = S.min(axis=0) - pad
    hi = S.max(axis=0) + pad
    bdims = np.maximum(1, np.ceil((hi - lo) / (BLOCK * h)).astype(np.int64))
    cells = candidate_cells(S, gap, lo, h, bdims, band_mm, workers=q.cpu_threads)
    centres = lo + h * (cells + 0.5)
    t_cells = time.perf_counter() - t0

    # exact answers at the centres (BVH path), then the list radius; a cell is in the band when
    # its centre is within band_mm + hd of this geometry's wall or of a sample of any wall
    from scipy.spatial import cKDTree

    ds = cKDTree(S).query(centres, k=1, distance_upper_bound=band_mm + hd, workers=q.cpu_threads)[0]
    res = q._query_local(centres, geometry, band=False)
    d = np.abs(res.distance)
    ok = (res.status == STATUS_EXACT) & np.isfinite(d) & ((d <= band_mm + hd) | (ds <= band_mm + hd))
    cells, centres, d = cells[ok], centres[ok], d[ok]
    tol = q.tol_mm
    radius = (d + 2.0 * hd) * (1.0 + 1e-5) + 8.0 * tol
    n = len(cells)
    if geometry == "capsules":
        c = q._caps
        a = c.arrays
        head = [c.bvh.id, a["prim_a"], a["prim_b"], a["prim_c"]]
        kern = K.band_capsule_lists_kernel
    else:
        m = q._mesh
        head = [m["mesh"].id, m["tri_a"], m["tri_b"], m["tri_c"]]
        kern = K.band_mesh_lists_kernel
    kmax = int(max_list)
    cnt = np.zeros(0, np.int64)
    rest = np.zeros(0, np.float32)
    idx_parts, key_parts, grad_parts = [], [], []
    step = max(1, (1 << 24) // kmax)  # cells per launch (bounds the scratch: 16 M entries)
    for s0 in range(0, n, step):
        s1 = min(n, s0 + step)
        m_ = s1 - s0
        c_w = wp.array(centres[s0:s1].astype(np.float32), dtype=wp.vec3, device=dev)
        r_w = wp.array(radius[s0:s1].astype(np.float32), dtype=wp.float32, device=dev)
        counts = wp.zeros(m_, dtype=wp.int32, device=dev)
        rest_w = wp.zeros(m_, dtype=wp.float32, device=dev)
        ci = wp.zeros(m_ * kmax, dtype=wp.int32, device=dev)
        ck = wp.zeros(m_ * kmax, dtype=wp.float32, device=dev)
        cg = wp.zeros(m_ * kmax, dtype=wp.vec3, device=dev)
        wp.launch(kern, dim=m_, device=dev, inputs=head + [c_w, r_w, kmax], outputs=[counts, rest_w, ci, ck, cg])
        cn = counts.numpy().astype(np.int64)
        used = (np.arange(kmax)[None, :] < cn[:, None]).ravel()
        idx_parts.append(ci.numpy()[used])
        key_parts.append(ck.numpy()[used])
        grad_parts.append(cg.numpy()[used])
        cnt = np.concatenate([cnt, cn])
        rest = np.concatenate([rest, rest_w.numpy()])
    keep = cnt > 0
    # drop the cells' entries that are not kept (none have entries when cnt == 0)
    cells, cnt, rest = cells[keep], cnt[keep], rest[keep]
    n = len(cells)
    starts = np.zeros(n, np.int64)
    if n:
        starts[1:] = np.cumsum(cnt)[:-1]
    total = int(cnt.sum())
    if total >= 2 ** 31:
        raise MemoryError(f"band of {geometry}: {total} candidates do not fit int32 offsets")
    idx_all = np.concatenate(idx_parts) if idx_parts else np.zeros(0, np.int32)
    key_all = np.concatenate(key_parts) if key_parts else np.zeros(0, np.float32)
    cand_idx = wp.array(idx_all if total else np.zeros(1, np.int32), dtype=wp.int32, device=dev)
    cand_key = wp.array(key_all if total else np.zeros(1, np.float32), dtype=wp.float32, device=dev)
    grad_all = np.concatenate(grad_parts) if grad_parts else np.zeros((0, 3), np.float32)
    cand_grad = wp.array(grad_all if total else np.zeros((1, 3), np.float32), dtype=wp.vec3, device=dev)

    # bricks
    blk = cells // BLOCK
    bkey = (blk[:, 2] * bdims[1] + blk[:, 1]) * bdims[0] + blk[:, 0]
    ub, brick = np.unique(bkey, return_inverse=True)
    table = np.full(int(np.prod(bdims)), -1, np.int32)
    table[ub] = np.arange(len(ub), dtype=np.int32)
    loc = cells % BLOCK
    slot = brick * BLOCK ** 3 + (loc[:, 2] * BLOCK + loc[:, 1]) * BLOCK + loc[:, 0]
    rng = np.zeros((max(len(ub), 1) * BLOCK ** 3, 2), np.int32)
    rng[slot, 0] = starts
    rng[slot, 1] = cnt
    rst = np.full(len(rng), np.inf, np.float32)
    rst[slot] = rest
    band = Band(h=h, lo=lo, bdims=bdims,
                block_table=wp.array(table, dtype=wp.int32, device=dev),
                cell_range=wp.array(rng, dtype=wp.vec2i, device=dev),
                cell_rest=wp.array(rst, dtype=wp.float32, device=dev),
                cand_idx=cand_idx, cand_key=cand_key, cand_grad=cand_grad)
    nbytes = table.nbytes + rng.nbytes + rst.nbytes + 20 * max(total, 1)
    band.stats = dict(cell_mm=h, band_mm=float(band_mm), cells=int(n), candidates=total,
                      mean_list=float(total / max(n, 1)), list_cap=kmax,
                      truncated=int(np.isfinite(rest).sum()), bricks=int(len(ub)), bytes=int(nbytes),
                      build_s=time.perf_counter() - t0, cell_search_s=t_cells)
    return band
