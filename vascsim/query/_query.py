"""The query object: builds each geometry on its device once, then answers batches of points
(see :mod:`vascsim.query` for the semantics). One class, 650 lines: its geometry builders and
its launcher share the device state they set up."""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from recon.errors import InputError

from ._lumen import (_as_array, _point_segment_distance, _pseudo_normals, _seed_grid, _triangulate,
                     _wall_samples, lumen_from_graph, lumen_from_sections)
from ._types import _F32_EPS, _LUMEN_KEYS, _SURFACE_KEYS, GEOMETRIES, QueryBuffers, QueryResult, _to_mm, _wp

# ----------------------------------------------------------------------------- geometry
@dataclass
class _Capsules:
    n: int
    arrays: dict = field(default_factory=dict)
    bvh: object = None
    grid: dict = field(default_factory=dict)


class VesselQuery:
    """Signed distance, wall point, normal and branch of points near a vessel.

    Build with :meth:`from_scene`, :meth:`from_arrays` or :meth:`from_graph_surface`;
    then :meth:`query` (allocating, NumPy in and out) or :meth:`query_into`
    (preallocated Warp arrays, for the hot loop). See the module docstring for the
    exact semantics of each geometry.

    Parameters (keyword-only, shared by the constructors)
    ----------
    device : str
        Warp device, ``"cpu"`` or ``"cuda:0"``.
    grid_cells : int
        Cells of the seed grid that bounds the cold-start search radius (capsules).
    sample_spacing_mm : float or None
        Spacing of the wall samples used to build that grid (default: half the
        median lumen radius).
    max_coord_mm : float
        Points further than this (per axis) from the scene centre get ``STATUS_FAR``.
    cpu_threads : int or None
        Threads over which CPU launches are split (default: ``os.cpu_count()``).
    mesh_sign : {"normal", "winding"}
        Inside/outside test of the mesh geometry.
    bvh_leaf_size : int
        Primitives per BVH leaf (capsules).
    reorder : bool
        Visit batches of 4096 points or more in Morton order of their position (a radix sort
        of 30-bit codes; results stay in input order): neighbouring threads then walk the same
        part of the BVH, which saves cache misses on the CPU and divergence on the GPU.
    band : bool
        Answer points near the wall through the narrow-band candidate lists of
        :mod:`vascsim.query._band` (a cell lookup and a few candidates instead of a BVH
        traversal; exact, the same answers as the BVH path up to float32 rounding and the
        choice among equally near wall points). ``False`` forces the BVH path everywhere.
        The band of a geometry is built by :meth:`prepare` or on the first batch that uses it.
    band_cell_mm : float or None
        Cell side of the band (default: ``min(0.25, median lumen radius / 2)`` mm for the
        capsules, ``min(0.25, median edge)`` for the mesh; doubled by steps of 2^(1/3) while
        the band would hold more than ``band_max_cells`` cells).
    band_mm : float
        Half-width of the band around the wall(s), mm (points further away take the BVH path).
    band_max_list : int
        Candidates kept per cell (the nearest to its centre); the smallest key left out
        certifies an answer found within the list, else the point takes the BVH path.
    band_min_points : int
        Batches smaller than this take the BVH path (a single launch, for the guidewire
        harness's few hundred points per step, which it can record and replay).
    band_max_cells : int
        Upper bound on the band's cells (memory: about 8 bytes a cell plus 8 a candidate).
    """

    def __init__(self, *, lumen: dict | None, surface: tuple | None, device: str = "cpu",
                 grid_cells: int = 1 << 19, sample_spacing_mm: float | None = None,
                 max_coord_mm: float = 1e6, cpu_threads: int | None = None,
                 mesh_sign: str = "normal", bvh_leaf_size: int = 2, reorder: bool = True,
                 band: bool = True, band_cell_mm: float | None = None, band_mm: float = 0.5,
                 band_max_list: int = 16, band_min_points: int = 4096, band_max_cells: int = 6_000_000):
        if lumen is None and surface is None:
            raise InputError("VesselQuery: neither lumen arrays nor a surface were given")
        if mesh_sign not in ("normal", "winding"):
            raise InputError(f"mesh_sign={mesh_sign!r}: expected 'normal' or 'winding'")
        if int(grid_cells) < 1:
            raise InputError(f"grid_cells={grid_cells}: expected a positive integer")
        if not (float(max_coord_mm) > 0):
            raise InputError(f"max_coord_mm={max_coord_mm}: expected a positive length")
        wp = _wp()
        try:
            self.device = wp.get_device(device)
        except Exception as e:  # warp raises RuntimeError/ValueError for unknown devices
            raise InputError(f"device={device!r}: not available ({e})") from None
        self.grid_cells = int(grid_cells)
        self.sample_spacing_mm = sample_spacing_mm
        self.max_coord_mm = float(max_coord_mm)
        self.cpu_threads = max(1, int(cpu_threads if cpu_threads is not None else (os.cpu_count() or 1)))
        self.mesh_sign = mesh_sign
        self.bvh_leaf_size = int(bvh_leaf_size)
        self.reorder = bool(reorder)
        if band_cell_mm is not None and not (float(band_cell_mm) > 0):
            raise InputError(f"band_cell_mm={band_cell_mm}: expected a positive length or None")
        if not (float(band_mm) >= 0):
            raise InputError(f"band_mm={band_mm}: expected a non-negative length")
        self.band = bool(band)
        self.band_cell_mm = None if band_cell_mm is None else float(band_cell_mm)
        self.band_mm = float(band_mm)
        self.band_max_list = int(band_max_list)
        self.band_min_points = int(band_min_points)
        self.band_max_cells = int(band_max_cells)
        self._bands: dict = {}
        self.report: dict = {}
        self._lumen = self._check_lumen(lumen) if lumen is not None else None
        self._surface = self._check_surface(surface) if surface is not None else None
        # local frame: centre of everything, so float32 keeps precision on coordinates of 100s of mm
        boxes = []
        if self._lumen is not None:
            L = self._lumen
            r = np.maximum(L["lumen_r0"], L["lumen_r1"])[:, None]
            boxes += [np.minimum(L["lumen_p0"], L["lumen_p1"]) - r, np.maximum(L["lumen_p0"], L["lumen_p1"]) + r]
        if self._surface is not None:
            boxes.append(self._surface[0])
        allp = np.concatenate(boxes)
        self.bounds_mm = (allp.min(axis=0), allp.max(axis=0))
        self.origin_mm = 0.5 * (self.bounds_mm[0] + self.bounds_mm[1])
        half = float(np.max(self.bounds_mm[1] - self.origin_mm))
        self.tol_mm = 16.0 * _F32_EPS * max(1.0, half)
        self._caps = None
        self._mesh = None
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_arrays(cls, *, lumen_p0=None, lumen_p1=None, lumen_r0=None, lumen_r1=None, lumen_branch=None,
                    lumen_segment=None, lumen_s0=None, lumen_s1=None, surface_vertices=None,
                    surface_faces=None, surface_face_branch=None, **kwargs) -> "VesselQuery":
        """From the ``vessel.npz`` arrays (mm). Either the four ``lumen_p0/p1/r0/r1`` or the
        surface pair may be omitted; missing ids default to -1 and arc lengths to the
        segment's own cumulative length."""
        lumen = None
        if lumen_p0 is not None or lumen_p1 is not None:
            lumen = dict(lumen_p0=lumen_p0, lumen_p1=lumen_p1, lumen_r0=lumen_r0, lumen_r1=lumen_r1,
                         lumen_branch=lumen_branch, lumen_segment=lumen_segment, lumen_s0=lumen_s0,
                         lumen_s1=lumen_s1)
        surface = None
        if surface_vertices is not None or surface_faces is not None:
            surface = (surface_vertices, surface_faces, surface_face_branch)
        return cls(lumen=lumen, surface=surface, **kwargs)

    @classmethod
    def from_scene(cls, scene_dir, **kwargs) -> "VesselQuery":
        """From a scene directory's ``vessel.npz`` (see docs/architecture.md, scene contract)."""
        path = Path(scene_dir)
        npz = path / "vessel.npz" if path.is_dir() else path
        if not npz.is_file():
            raise InputError(f"scene_dir={str(scene_dir)!r}: no vessel.npz found (expected {npz})")
        try:
            with np.load(npz, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except Exception as e:  # a corrupt or foreign file
            raise InputError(f"{npz}: not a readable .npz file ({e})") from None
        have_lumen = all(k in data for k in _LUMEN_KEYS[:4])
        have_surface = all(k in data for k in _SURFACE_KEYS[:2])
        if not have_lumen and not have_surface:
            raise InputError(f"{npz}: has neither the lumen arrays {list(_LUMEN_KEYS[:4])} nor the surface "
                             f"arrays {list(_SURFACE_KEYS[:2])} (found {sorted(data)})")
        kw = {k: data.get(k) for k in _LUMEN_KEYS + _SURFACE_KEYS}
        if not have_lumen:
            for k in _LUMEN_KEYS:
                kw[k] = None
        if not have_surface:
            for k in _SURFACE_KEYS:
                kw[k] = None
        q = cls.from_arrays(**kw, **kwargs)
        q.report["source"] = str(npz)
        return q

    @classmethod
    def from_graph_surface(cls, graph, surface=None, **kwargs) -> "VesselQuery":
        """From a :class:`recon.graph.VascularGraph` and optionally a surface: a ``PolyMesh``,
        a ``VesselSurface`` (its finest level; its ``sections`` then give the lumen round
        cones, as the scene builder does) or ``(vertices, faces[, face_branch])``. Without
        sections the round cones join consecutive centerline samples of the graph."""
        secs = getattr(surface, "sections", None)
        lumen = lumen_from_sections(secs) if secs else lumen_from_graph(graph)
        surf = None
        if surface is not None:
            v, f, fb = _triangulate(surface)
            surf = (v, f, fb)
        return cls(lumen=lumen, surface=surf, **kwargs)

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _check_lumen(lumen: dict) -> dict:
        p0 = _as_array("lumen_p0", lumen.get("lumen_p0"), dtype=np.float64, shape_tail=(3,))
        n = len(p0)
        if n == 0:
            raise InputError("lumen_p0: no segments (shape (0, 3))")
        p1 = _as_array("lumen_p1", lumen.get("lumen_p1"), dtype=np.float64, shape_tail=(3,))
        r0 = _as_array("lumen_r0", lumen.get("lumen_r0"), dtype=np.float64)
        r1 = _as_array("lumen_r1", lumen.get("lumen_r1"), dtype=np.float64)
        out = dict(lumen_p0=p0, lumen_p1=p1, lumen_r0=r0, lumen_r1=r1)
        for k, v in out.items():
            if len(v) != n:
                raise InputError(f"{k}: {len(v)} rows, expected {n} (one per lumen segment)")
        for k in ("lumen_branch", "lumen_segment"):
            a = _as_array(k, lumen.get(k), dtype=np.int64, allow_none=True)
            out[k] = np.full(n, -1, np.int64) if a is None else a
        seglen = np.linalg.norm(p1 - p0, axis=1)
        s0 = _as_array("lumen_s0", lumen.get("lumen_s0"), dtype=np.float64, allow_none=True)
        s1 = _as_array("lumen_s1", lumen.get("lumen_s1"), dtype=np.float64, allow_none=True)
        out["lumen_s0"] = np.zeros(n) if s0 is None else s0
        out["lumen_s1"] = out["lumen_s0"] + seglen if s1 is None else s1
        for k, v in out.items():
            if len(v) != n:
                raise InputError(f"{k}: {len(v)} rows, expected {n} (one per lumen segment)")
            if not np.all(np.isfinite(v)):
                i = int(np.nonzero(~np.isfinite(v).reshape(n, -1).all(axis=1))[0][0])
                raise InputError(f"{k}: row {i} is NaN or infinite")
        for k in ("lumen_r0", "lumen_r1"):
            if np.any(out[k] <= 0):
                i = int(np.argmin(out[k]))
                raise InputError(f"{k}: row {i} is {out[k][i]}, expected a radius > 0 mm")
        return out

    @staticmethod
    def _check_surface(surface: tuple) -> tuple:
        v, f, fb = surface
        v = _as_array("surface_vertices", v, dtype=np.float64, shape_tail=(3,))
        f = _as_array("surface_faces", f, dtype=np.int64, shape_tail=(3,))
        if len(f) == 0:
            raise InputError("surface_faces: no triangles")
        if not np.all(np.isfinite(v)):
            raise InputError("surface_vertices: contains NaN or infinite coordinates")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(f"surface_faces: indices span {f.min()}..{f.max()}, expected 0..{len(v) - 1}")
        fb = np.full(len(f), -1, np.int64) if fb is None else _as_array(
            "surface_face_branch", fb, dtype=np.int64)
        if len(fb) != len(f):
            raise InputError(f"surface_face_branch: {len(fb)} rows, expected {len(f)} (one per triangle)")
        return v, f, fb

    @property
    def geometries(self) -> tuple:
        """Geometries this query can answer on."""
        g = []
        if self._lumen is not None:
            g.append("capsules")
        if self._surface is not None:
            g.append("mesh")
        return tuple(g)

    def _check_geometry(self, geometry):
        if geometry not in GEOMETRIES:
            raise InputError(f"geometry={geometry!r}: expected one of {list(GEOMETRIES)}")
        if geometry not in self.geometries:
            what = "lumen_* arrays" if geometry == "capsules" else "surface_vertices/surface_faces"
            raise InputError(f"geometry={geometry!r}: this vessel has no {what}")

    # ------------------------------------------------------------------ building
    def prepare(self, geometry: str = "capsules") -> "VesselQuery":
        """Build the device structures of ``geometry`` now (else on first use)."""
        self._check_geometry(geometry)
        with self._lock:
            if geometry == "capsules" and self._caps is None:
                self._caps = self._build_capsules()
            if geometry == "mesh" and self._mesh is None:
                self._mesh = self._build_mesh()
        if self.band:
            self._band(geometry)
        return self

    def _band(self, geometry):
        """The narrow band of ``geometry`` (built on first use; see :mod:`vascsim.query._band`)."""
        b = self._bands.get(geometry)
        if b is not None:
            return b
        with self._lock:
            if geometry in self._bands:
                return self._bands[geometry]
            from ._band import build_band

            if geometry == "capsules" and self._caps is None:
                self._caps = self._build_capsules()
            if geometry == "mesh" and self._mesh is None:
                self._mesh = self._build_mesh()
            h = self.band_cell_mm
            if h is None:
                if geometry == "capsules":
                    r_all = np.concatenate([self._lumen["lumen_r0"], self._lumen["lumen_r1"]])
                    h = min(0.25, 0.5 * float(np.median(r_all)))
                else:
                    v, f, _ = self._surface
                    e = np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1)
                    h = min(0.25, float(np.median(e)))
                h = max(h, 64.0 * self.tol_mm)
                # memory: about area * (2 band + 2 h) / h^3 cells
                area = self._wall_area()
                while area * (2 * self.band_mm + 2 * h) / h ** 3 > self.band_max_cells:
                    h *= 2.0 ** (1.0 / 3.0)
            b = build_band(self, geometry, cell_mm=h, band_mm=self.band_mm, max_list=self.band_max_list)
            self._bands[geometry] = b
            self.report[f"band_{geometry}"] = b.stats
        return b

    def _wall_area(self) -> float:
        if self._surface is not None:
            v, f, _ = self._surface
            t = v[f]
            return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())
        L = self._lumen
        ln = np.linalg.norm(L["lumen_p1"] - L["lumen_p0"], axis=1)
        return float(np.sum(np.pi * (L["lumen_r0"] + L["lumen_r1"]) * ln) + 4 * np.pi * np.max(L["lumen_r0"]) ** 2)

    def _query_local(self, local, geometry, *, band: bool):
        """Answers (local frame, mm) for ``local`` (m, 3) float64 local-frame points, NumPy out."""
        wp = _wp()
        n = len(local)
        out = self.allocate(n)
        if n:
            pts = wp.array(np.asarray(local, np.float32), dtype=wp.vec3, device=self.device)
            self._launch(pts, out, geometry, 1.0, np.zeros(3), 1.0, np.zeros(3), False, band=band)
        return out.numpy(geometry=geometry)

    def _prim_arrays(self):
        """Packed round cones in the local frame (float64, host)."""
        L = self._lumen
        o = self.origin_mm
        p0, p1 = L["lumen_p0"] - o, L["lumen_p1"] - o
        r0, r1 = L["lumen_r0"], L["lumen_r1"]
        d = p1 - p0
        ln = np.linalg.norm(d, axis=1)
        scale = max(1.0, float(np.max(np.abs(np.concatenate([p0, p1])))))
        degen = (ln <= np.abs(r0 - r1) * (1.0 + 1e-9)) | (ln <= 1e-9 * scale)
        e = np.where(ln[:, None] > 0, d / np.where(ln > 0, ln, 1.0)[:, None], np.array([1.0, 0.0, 0.0]))
        sn = np.where(degen, 0.0, (r0 - r1) / np.where(ln > 0, ln, 1.0))
        cs = np.sqrt(np.maximum(0.0, 1.0 - sn * sn))
        big1 = degen & (r1 > r0)
        a = np.where(big1[:, None], p1, p0)
        ra = np.where(big1, r1, r0)
        rb = np.where(degen, ra, r1)
        lnp = np.where(degen, 0.0, ln)
        A = np.concatenate([a, ra[:, None]], axis=1)
        B = np.concatenate([e, lnp[:, None]], axis=1)
        C = np.stack([rb, sn, cs, np.zeros_like(sn)], axis=1)
        w = d / np.where(ln > 0, ln * ln, np.inf)[:, None]
        lo = np.minimum(p0 - r0[:, None], p1 - r1[:, None])
        hi = np.maximum(p0 + r0[:, None], p1 + r1[:, None])
        # bounding sphere, radius rounded up so that float32 never makes it too small
        mid = a + 0.5 * lnp[:, None] * e
        rho = (0.5 * lnp + np.maximum(ra, rb)) * (1 + 1e-6) + 1e-6 * scale
        sphere = np.concatenate([mid, rho[:, None]], axis=1)
        return dict(A=A, B=B, C=C, p0=p0, w=w, lo=lo, hi=hi, degenerate=degen, sphere=sphere)

    def _build_capsules(self) -> _Capsules:
        wp = _wp()
        from . import _kernels as K

        dev = self.device
        L = self._lumen
        P = self._prim_arrays()
        n = len(P["A"])
        tol = self.tol_mm
        arr = dict(
            prim_a=wp.array(P["A"].astype(np.float32), dtype=wp.vec4, device=dev),
            prim_b=wp.array(P["B"].astype(np.float32), dtype=wp.vec4, device=dev),
            prim_c=wp.array(P["C"].astype(np.float32), dtype=wp.vec4, device=dev),
            prim_sphere=wp.array(P["sphere"].astype(np.float32), dtype=wp.vec4, device=dev),
            prim_p0=wp.array(P["p0"].astype(np.float32), dtype=wp.vec3, device=dev),
            prim_w=wp.array(P["w"].astype(np.float32), dtype=wp.vec3, device=dev),
            prim_s=wp.array(np.stack([L["lumen_s0"], L["lumen_s1"]], 1).astype(np.float32), dtype=wp.vec2,
                            device=dev),
            prim_branch=wp.array(L["lumen_branch"].astype(np.int32), dtype=wp.int32, device=dev),
            prim_segment=wp.array(L["lumen_segment"].astype(np.int32), dtype=wp.int32, device=dev),
        )
        pad = 2.0 * tol
        lowers = wp.array((P["lo"] - pad).astype(np.float32), dtype=wp.vec3, device=dev)
        uppers = wp.array((P["hi"] + pad).astype(np.float32), dtype=wp.vec3, device=dev)
        bvh = wp.Bvh(lowers, uppers, constructor="sah", leaf_size=self.bvh_leaf_size)
        caps = _Capsules(n=n, arrays=arr, bvh=bvh)
        caps.lowers, caps.uppers = lowers, uppers  # the Bvh keeps pointers to these

        # ---- seed grid. X: wall samples of every primitive (points of the union);
        # Y: X moved outward by eps and kept where outside every primitive. For any p,
        # |p - x| (x in the union) bounds the distance outside and |p - y| (y outside)
        # bounds the depth inside, so ub(c) = max(d(c, X), d(c, Y)) + |p - c| bounds both.
        r_all = np.concatenate([L["lumen_r0"], L["lumen_r1"]])
        h = float(self.sample_spacing_mm or 0.5 * np.median(r_all))
        X, Xn, owner = _wall_samples(P, h)
        eps = 0.1 * h
        Y = X + eps * Xn
        ys = wp.array(Y.astype(np.float32), dtype=wp.vec3, device=dev)
        cov = wp.zeros(len(Y), dtype=wp.int32, device=dev)
        # outside every primitive by more than tol (tol passed negated: "covered" if f < +tol)
        wp.launch(K.sample_cover_kernel, dim=len(Y), device=dev,
                  inputs=[bvh.id, arr["prim_a"], arr["prim_b"], arr["prim_c"], ys, -tol], outputs=[cov])
        keep = cov.numpy() == 0
        S, So = Y[keep], owner[keep]
        if len(S) == 0:  # everything covered (cannot happen for bounded primitives); fall back
            S, So = X + (np.max(r_all) * 4) * Xn, owner
        self.report.update(capsule_primitives=n, wall_samples=int(len(X)), outside_samples=int(len(S)),
                           sample_spacing_mm=h)

        lo = P["lo"].min(axis=0)
        hi = P["hi"].max(axis=0)
        ext = hi - lo
        pad = max(0.05 * float(ext.max()), 2.0 * float(r_all.max()))
        lo, hi = lo - pad, hi + pad
        ext = hi - lo
        gh = float((np.prod(ext) / self.grid_cells) ** (1.0 / 3.0))
        dims = np.maximum(1, np.ceil(ext / gh).astype(np.int64))
        ub, seeds = _seed_grid(X, S, So, lo, gh, dims, workers=self.cpu_threads)
        ub = ub * (1.0 + 1e-6) + 4.0 * tol
        caps.grid = dict(
            lo=wp.vec3(*lo.astype(np.float32)), h=gh, dims=wp.vec3i(*dims.astype(np.int32)),
            seeds=wp.array(seeds.astype(np.int32), dtype=wp.int32, device=dev),
            ub=wp.array(ub.astype(np.float32), dtype=wp.float32, device=dev))
        self.report.update(grid_dims=dims.tolist(), grid_cell_mm=gh)
        caps.struct = K.Capsules()
        caps.struct.bvh_id = bvh.id
        for name, a in arr.items():
            setattr(caps.struct, name, a)
        caps.grid_struct = K.SeedGrid()
        for name, v in caps.grid.items():
            setattr(caps.grid_struct, name, v)
        return caps

    def _build_mesh(self):
        wp = _wp()
        dev = self.device
        v, f, fb = self._surface
        vl = v - self.origin_mm
        tri = vl[f]
        vol = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
        flipped = vol < 0
        if flipped:
            f = f[:, [0, 2, 1]]
        self.report.update(mesh_faces=int(len(f)), mesh_vertices=int(len(v)), mesh_signed_volume_mm3=abs(vol),
                           mesh_flipped=bool(flipped))
        points = wp.array(vl.astype(np.float32), dtype=wp.vec3, device=dev)
        indices = wp.array(f.astype(np.int32).ravel(), dtype=wp.int32, device=dev)
        mesh = wp.Mesh(points=points, indices=indices, support_winding_number=(self.mesh_sign == "winding"))
        face_prim = self._face_primitives(vl, f, fb)
        vn, en = _pseudo_normals(vl, f)
        tri = vl[f].astype(np.float32)
        m = dict(mesh=mesh, points=points, indices=indices,
                 tri_a=wp.array(tri[:, 0], dtype=wp.vec3, device=dev),
                 tri_b=wp.array(tri[:, 1], dtype=wp.vec3, device=dev),
                 tri_c=wp.array(tri[:, 2], dtype=wp.vec3, device=dev),
                 vert_normal=wp.array(vn.astype(np.float32), dtype=wp.vec3, device=dev),
                 edge_normal=wp.array(en.reshape(-1, 3).astype(np.float32), dtype=wp.vec3, device=dev),
                 face_branch=wp.array(fb.astype(np.int32), dtype=wp.int32, device=dev),
                 face_prim=wp.array(face_prim.astype(np.int32), dtype=wp.int32, device=dev))
        if self._lumen is not None:
            P = self._prim_arrays()
            L = self._lumen
            m.update(prim_p0=wp.array(P["p0"].astype(np.float32), dtype=wp.vec3, device=dev),
                     prim_w=wp.array(P["w"].astype(np.float32), dtype=wp.vec3, device=dev),
                     prim_s=wp.array(np.stack([L["lumen_s0"], L["lumen_s1"]], 1).astype(np.float32),
                                     dtype=wp.vec2, device=dev),
                     prim_segment=wp.array(L["lumen_segment"].astype(np.int32), dtype=wp.int32, device=dev))
        else:
            z3 = wp.zeros(1, dtype=wp.vec3, device=dev)
            m.update(prim_p0=z3, prim_w=z3, prim_s=wp.zeros(1, dtype=wp.vec2, device=dev),
                     prim_segment=wp.zeros(1, dtype=wp.int32, device=dev))
        from . import _kernels as K

        st = K.Surface()
        st.mesh_id = mesh.id
        st.mesh_indices = indices
        for name in ("tri_a", "tri_b", "tri_c", "vert_normal", "edge_normal", "face_branch", "face_prim",
                     "prim_p0", "prim_w", "prim_s", "prim_segment"):
            setattr(st, name, m[name])
        m["struct"] = st
        return m

    def _face_primitives(self, vl, f, fb):
        """For each face, the lumen primitive of the same branch nearest to its centroid (-1: none):
        the capsule query's answering primitive where its branch agrees, else the nearest of the
        face's branch by point-to-axis distance."""
        out = np.full(len(f), -1, np.int64)
        if self._lumen is None:
            return out
        L = self._lumen
        o = self.origin_mm
        cen = vl[f].mean(axis=1)
        if self._caps is None:
            self._caps = self._build_capsules()
        res = self._query_local(cen, "capsules", band=False)
        pb = L["lumen_branch"]
        ok = (res.index >= 0) & (fb >= 0)
        ok[ok] = pb[res.index[ok]] == fb[ok]
        out[ok] = res.index[ok]
        rest = np.nonzero(~ok & (fb >= 0))[0]
        for b in np.unique(fb[rest]):
            prims = np.nonzero(pb == b)[0]
            if len(prims) == 0:
                continue
            faces = rest[fb[rest] == b]
            a, c = L["lumen_p0"][prims] - o, L["lumen_p1"][prims] - o
            chunk = max(1, 2_000_000 // len(prims))
            for s in range(0, len(faces), chunk):
                fs = faces[s:s + chunk]
                out[fs] = prims[np.argmin(_point_segment_distance(cen[fs], a, c), axis=1)]
        self.report["mesh_faces_branch_fallback"] = int(len(rest))
        return out

    # ------------------------------------------------------------------ queries
    def allocate(self, n: int) -> QueryBuffers:
        """Output buffers for ``n`` points on this query's device."""
        if int(n) < 0:
            raise InputError(f"n={n}: expected a non-negative number of points")
        return QueryBuffers(int(n), self.device)

    def query(self, points, *, geometry: str = "capsules", units: str = "mm",
              warm_from: QueryResult | None = None) -> QueryResult:
        """Answer for ``points`` ``(n, 3)`` (float, in ``units``); returns a :class:`QueryResult`.

        ``warm_from`` (a previous result for the same ``n`` points) seeds the search
        with its wall points; the answers are the same as without it.
        """
        wp = _wp()
        self._check_geometry(geometry)
        k = _to_mm(units)
        P = np.asarray(points, dtype=np.float64)
        if P.ndim != 2 or P.shape[1] != 3:
            raise InputError(f"points: shape {P.shape}, expected (n, 3)")
        n = len(P)
        local = P * k - self.origin_mm
        with np.errstate(invalid="ignore"):
            big = np.isfinite(local) & (np.abs(local) > 1e30)
        local = np.where(big, np.sign(local) * 1e30, local)  # keep float32 finite where the input was finite
        out = self.allocate(n)
        warm = False
        if warm_from is not None:
            if len(warm_from) != n:
                raise InputError(f"warm_from: {len(warm_from)} points, expected {n}")
            kw = _to_mm(warm_from.units)
            ql = np.asarray(warm_from.closest, np.float64) * kw - self.origin_mm
            out.closest.assign(wp.array(ql.astype(np.float32), dtype=wp.vec3, device=self.device))
            out.status.assign(wp.array(np.asarray(warm_from.status, np.int32), dtype=wp.int32, device=self.device))
            warm = True
        if n:
            pts = wp.array(local.astype(np.float32), dtype=wp.vec3, device=self.device)
            self._launch(pts, out, geometry, 1.0, np.zeros(3), 1.0, np.zeros(3), warm)
        res = out.numpy(geometry=geometry, units=str(units))
        res.closest = (res.closest + self.origin_mm) / k
        res.distance = res.distance / k
        res.arclength = res.arclength / k
        return res

    def query_into(self, points, *, out: QueryBuffers, geometry: str = "capsules", units: str = "mm",
                   warm: bool = False) -> QueryBuffers:
        """Allocation-free twin of :meth:`query`: ``points`` is a Warp ``vec3`` array on this
        device, in ``units``; answers go into ``out`` (from :meth:`allocate`), in ``units``.

        With ``warm=True`` the previous contents of ``out.closest``/``out.status`` (the
        last answers for the same points) shrink the search. On CUDA the launch is
        asynchronous; ``out`` is ready once the device is synchronised.
        """
        wp = _wp()
        self._check_geometry(geometry)
        if not isinstance(out, QueryBuffers):
            raise InputError("out: expected QueryBuffers from VesselQuery.allocate(n)")
        if not isinstance(points, wp.array) or points.dtype != wp.vec3 or points.ndim != 1:
            raise InputError("points: expected a 1-D warp array of wp.vec3 (float32)")
        if len(points) != out.n:
            raise InputError(f"points: {len(points)} points but out holds {out.n}")
        if points.device != self.device or out.device != self.device:
            raise InputError(f"points/out: must live on {self.device}, got {points.device}/{out.device}")
        k = _to_mm(units)
        if out.n:
            self._launch(points, out, geometry, k, self.origin_mm, 1.0 / k, self.origin_mm, bool(warm))
        return out

    def _launch(self, pts, out: QueryBuffers, geometry, in_scale, in_shift, out_scale, out_shift, warm,
                band=None):
        wp = _wp()
        from . import _kernels as K

        n = out.n
        dev = self.device
        use_band = self.band if band is None else bool(band)
        use_band = use_band and n >= self.band_min_points
        if use_band:
            bnd = self._band(geometry)
        elif geometry == "capsules" and self._caps is None or geometry == "mesh" and self._mesh is None:
            with self._lock:
                if geometry == "capsules" and self._caps is None:
                    self._caps = self._build_capsules()
                if geometry == "mesh" and self._mesh is None:
                    self._mesh = self._build_mesh()
        threads = self.cpu_threads if dev.is_cpu else 1
        threads = max(1, min(threads, n // 4096 or 1))
        frame = K.Frame()
        frame.in_scale = float(in_scale)
        frame.in_shift = isf = wp.vec3(*np.asarray(in_shift, np.float32))
        frame.out_scale = float(out_scale)
        frame.out_shift = wp.vec3(*np.asarray(in_shift if out_shift is None else out_shift, np.float32))
        maxc = float(self.max_coord_mm)
        use_order = self.reorder and n >= 4096
        if use_order:
            keys, vals = out._sort_scratch()
            blo = self.bounds_mm[0] - self.origin_mm
            ext = np.maximum(self.bounds_mm[1] - self.bounds_mm[0], 1e-6)
            wp.launch(K.morton_kernel, dim=n, device=dev,
                      inputs=[pts, float(in_scale), isf, wp.vec3(*blo.astype(np.float32)),
                              wp.vec3(*(1024.0 / ext).astype(np.float32))], outputs=[keys, vals])
            wp.utils.radix_sort_pairs(keys, vals, n, end_bit=30)
            order = vals
        else:
            order = self._dummy_order()
        dummy = self._dummy_order()
        if use_band:
            pend_list, pend_count = out._pend_scratch(threads)
            pend_count.zero_()

        def views(lo, hi):
            if use_band:  # the BVH kernel visits the points the band kernel left, listed in pend_list
                return pts, out, pend_list[lo:hi]
            if use_order or (lo, hi) == (0, n):
                return pts, out, order[lo:hi] if use_order else order
            return pts[lo:hi], out.slice(lo, hi), order

        if geometry == "capsules":
            geom, grid = self._caps.struct, self._caps.grid_struct

            def bvh(lo, hi, i):
                p_, o, od = views(lo, hi)
                act = pend_count[i:i + 1] if use_band else dummy
                wp.launch(K.capsule_query_kernel, dim=hi - lo, device=dev, inputs=[
                    geom, grid, p_, od, int(use_order or use_band), act, int(use_band), frame,
                    int(warm), float(self.tol_mm), maxc, o._answers()])

            def near(lo, hi, i):
                wp.launch(K.capsule_band_kernel, dim=hi - lo, device=dev, inputs=[
                    geom, bnd.struct(), pts, order, int(use_order), int(lo), frame, float(self.tol_mm),
                    out._answers(), pend_list, int(lo), pend_count, int(i)])
        else:
            geom = self._mesh["struct"]
            winding = int(self.mesh_sign == "winding")

            def bvh(lo, hi, i):
                p_, o, od = views(lo, hi)
                act = pend_count[i:i + 1] if use_band else dummy
                wp.launch(K.mesh_query_kernel, dim=hi - lo, device=dev, inputs=[
                    geom, p_, od, int(use_order or use_band), act, int(use_band), frame,
                    int(warm), float(self.tol_mm), maxc, winding, o._answers()])

            def near(lo, hi, i):
                wp.launch(K.mesh_band_kernel, dim=hi - lo, device=dev, inputs=[
                    geom, bnd.struct(), pts, order, int(use_order), int(lo), frame, float(self.tol_mm),
                    out._answers(), pend_list, int(lo), pend_count, int(i)])

        def one(lo, hi, i):
            if use_band:
                near(lo, hi, i)
            bvh(lo, hi, i)

        if threads == 1:
            one(0, n, 0)
            return
        wp.load_module(K, device=dev)  # compile/load once, before threads launch concurrently
        edges = np.linspace(0, n, threads + 1).astype(int)
        ths = [threading.Thread(target=one, args=(edges[i], edges[i + 1], i)) for i in range(1, threads)]
        for t in ths:
            t.start()
        one(edges[0], edges[1], 0)
        for t in ths:
            t.join()

    def _dummy_order(self):
        wp = _wp()
        if getattr(self, "_order0", None) is None:
            self._order0 = wp.zeros(1, dtype=wp.int32, device=self.device)
        return self._order0
