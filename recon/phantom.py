"""The virtual vascular phantom of the paper's §3 and a CTA scan simulator for it.

The paper evaluates its method on "a Plexiglas box filled with silicon gel and
nylon tubing", 17 tubes of radii 0.78 to 2.34 mm forming a network with
bifurcations, vessel intersections and a cycle, scanned by CTA in 12
orientations at 0.6 x 0.6 x 1.25 mm. This module builds a virtual version whose
ground truth is exact:

* :func:`phantom_graph`: the 17 tubes as a :class:`~recon.graph.VascularGraph`
  in the phantom's own frame (mm, box centred on the origin). Tubes are nylon:
  constant radius each, from the set 0.78 / 1.17 / 1.56 / 1.95 / 2.34 mm. The
  network has 7 joints (3 with two parents), 2 independent cycles, an acute
  bifurcation whose children run within 2 mm of each other for 5 mm, and one
  separate tube (tube 16) laid along the inlet tube with a 2.0 mm surface gap
  (the "near-tangent vessels" that CTA merges at low resolution).
* the analytic surface: the union of round cones along every tube
  (:mod:`recon.sweep`), as a signed distance (:func:`truth_sdf`) and a fine mesh
  (:func:`truth_mesh`, marching cubes of the exact distance at 0.2 mm);
* :data:`ORIENTATIONS`: the 12 poses (45 and 90 degree rotations about one or
  more scanner axes; see the table there), pose ``6`` ("M7", 45 degrees about x
  then about z) being the paper's data set M7;
* :func:`simulate_scan`: a CTA volume of the posed phantom (gel box with walls
  of contrast-like intensity, partial volume by supersampling, a Gaussian
  point-spread function, Gaussian noise), deterministic from a seed.

Frames: the scanner's physical frame is ITK/LPS millimetres with identity
direction; the phantom centre sits at the scanner origin, and a pose rotates the
phantom about it (``x_scanner = R @ x_phantom``). Volumes are indexed
``(z, y, x)`` with voxel ``(k, j, i)`` at ``origin + (i, j, k) * spacing``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError
from .graph import VascularGraph

__all__ = ["TUBE_RADII_MM", "BOX_SIZE_MM", "WALL_MM", "Orientation", "ORIENTATIONS",
           "orientation_matrix", "phantom_graph", "truth_graph", "truth_cones", "truth_sdf",
           "truth_mesh", "truth_curvature_rms", "ScanParams", "PhantomScan", "simulate_scan",
           "write_volume", "strip_walls"]

#: the nylon tube radii used (mm); the paper's range is 0.78 to 2.34 mm
TUBE_RADII_MM = (0.78, 1.17, 1.56, 1.95, 2.34)
#: outer size of the Plexiglas box (x, y, z), mm
BOX_SIZE_MM = (60.0, 60.0, 40.0)
#: wall thickness of the box, mm
WALL_MM = 3.0

# Node positions, phantom frame, mm. The gel spans |x|, |y| <= 27, |z| <= 17;
# every tube stays >= 3 mm inside it so that the walls are separate objects.
_NODES = {
    0: (-21.0, -2.0, 0.0), 1: (-12.0, -2.0, 0.0), 2: (-3.0, 9.0, 3.0), 3: (-3.0, -12.0, -3.0),
    4: (8.0, 14.0, 5.0), 5: (20.0, 20.0, 8.0), 6: (15.0, 3.0, 2.0), 7: (22.0, 8.0, 8.0),
    8: (22.0, 2.0, 7.0), 9: (8.0, -14.0, -3.0), 10: (20.0, -20.0, -6.0), 11: (-15.0, -19.0, -8.0),
    12: (-21.0, 17.0, 6.0), 13: (-11.0, 17.0, 5.0), 14: (-4.0, 21.0, 10.0),
    # tube 16 runs along tube 0 at axis distance 2.34 + 0.78 + 2.0 mm (direction (0, -0.83, 0.56))
    15: (-22.0, -2.0 - 5.12 * 0.8290, 5.12 * 0.5592), 16: (-15.0, -2.0 - 5.12 * 0.8290, 5.12 * 0.5592),
}
# (source, target, radius mm, interior control points); flow from the inlets 0, 12 and 15.
_TUBES = (
    (0, 1, 2.34, ()),                                  # 0  inlet trunk
    (1, 2, 1.95, ((-9.0, 4.0, 1.0),)),                 # 1
    (1, 3, 1.95, ((-9.0, -8.0, -1.0),)),               # 2
    (2, 3, 1.17, ((3.0, 2.0, 1.0), (3.0, -7.0, -2.0))),  # 3  closes cycle 1-2-3
    (2, 4, 1.56, ((2.0, 13.0, 4.0),)),                 # 4
    (4, 5, 1.17, ((14.0, 18.0, 6.0),)),                # 5
    (4, 6, 1.17, ((12.0, 8.0, 3.0),)),                 # 6
    (6, 7, 0.78, ((18.0, 5.0, 4.0),)),                 # 7  acute pair, near-tangent
    (6, 8, 0.78, ((18.0, 3.0, 4.0),)),                 # 8
    (3, 9, 1.56, ((2.0, -15.0, -3.0),)),               # 9
    (9, 10, 1.17, ((14.0, -18.0, -5.0),)),             # 10
    (9, 6, 0.78, ((13.0, -8.0, -2.0), (15.0, -2.0, 0.0))),  # 11 closes cycle 2-4-6-9-3
    (3, 11, 1.17, ((-9.0, -17.0, -6.0),)),             # 12
    (12, 13, 1.56, ()),                                # 13 second inlet
    (13, 14, 1.17, ((-7.0, 20.0, 8.0),)),              # 14
    (13, 2, 1.17, ((-7.0, 13.0, 4.0),)),               # 15 second parent of node 2
    (15, 16, 0.78, ()),                                # 16 separate tube beside tube 0
)
_SAMPLE_MM = 0.5


@dataclass(frozen=True)
class Orientation:
    """One pose of the phantom in the scanner.

    Attributes
    ----------
    index : int
        0..11.
    name : str
        ``M1`` .. ``M12`` (the paper names its data set M7).
    rotations : tuple of (axis, degrees)
        Applied in order about the scanner's fixed axes (``"x"``, ``"y"``, ``"z"``).
    """

    index: int
    name: str
    rotations: tuple

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 rotation, ``x_scanner = matrix @ x_phantom``."""
        m = np.eye(3)
        for axis, deg in self.rotations:
            m = _axis_rotation(axis, deg) @ m
        return m

    @property
    def label(self) -> str:
        if not self.rotations:
            return "identity"
        return ", then ".join(f"{deg:g} deg about {axis}" for axis, deg in self.rotations)


def _axis_rotation(axis: str, degrees: float) -> np.ndarray:
    t = np.deg2rad(degrees)
    c, s = np.cos(t), np.sin(t)
    i = "xyz".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    m = np.eye(3)
    m[j, j], m[j, k], m[k, j], m[k, k] = c, -s, s, c
    return m


#: The 12 poses: 45 or 90 degree rotations about one or more scanner axes.
#: Index 6 (M7) is the paper's M7, "rotated of an angle of 45 on the x axis and on the z axis".
ORIENTATIONS = (
    Orientation(0, "M1", ()),
    Orientation(1, "M2", (("x", 90.0),)),
    Orientation(2, "M3", (("y", 90.0),)),
    Orientation(3, "M4", (("z", 90.0),)),
    Orientation(4, "M5", (("x", 45.0),)),
    Orientation(5, "M6", (("y", 45.0),)),
    Orientation(6, "M7", (("x", 45.0), ("z", 45.0))),
    Orientation(7, "M8", (("z", 45.0),)),
    Orientation(8, "M9", (("x", 45.0), ("y", 45.0))),
    Orientation(9, "M10", (("y", 45.0), ("z", 45.0))),
    Orientation(10, "M11", (("x", 90.0), ("z", 45.0))),
    Orientation(11, "M12", (("x", 45.0), ("y", 45.0), ("z", 45.0))),
)


def _orientation(orientation) -> Orientation:
    if isinstance(orientation, Orientation):
        return orientation
    try:
        k = int(orientation)
    except (TypeError, ValueError):
        k = -1
    if not 0 <= k < len(ORIENTATIONS) or k != orientation:
        raise InputError(f"orientation={orientation!r}; expected an integer 0..{len(ORIENTATIONS) - 1}")
    return ORIENTATIONS[k]


def orientation_matrix(orientation) -> np.ndarray:
    """(3, 3) float64 rotation of pose ``orientation`` (0..11): ``x_scanner = R @ x_phantom``."""
    return _orientation(orientation).matrix


def _tube_curve(points: np.ndarray, step: float) -> np.ndarray:
    """A natural cubic spline through ``points`` (chord-length knots), resampled every ~step mm."""
    from scipy.interpolate import CubicSpline

    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if len(points) == 2:
        n = max(2, int(np.ceil(seg[0] / step)) + 1)
        return points[0] + np.linspace(0.0, 1.0, n)[:, None] * (points[1] - points[0])
    knots = np.concatenate([[0.0], np.cumsum(seg)])
    spline = CubicSpline(knots, points, bc_type="natural")
    t = np.linspace(0.0, knots[-1], 4000)
    dense = spline(t)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    return spline(np.interp(np.linspace(0.0, s[-1], n), s, t))


@functools.lru_cache(maxsize=1)
def _phantom_graph_cached() -> VascularGraph:
    g = VascularGraph()
    for n, p in _NODES.items():
        g.add_node(p, n)
    for k, (a, b, r, ctrl) in enumerate(_TUBES):
        pts = _tube_curve(np.array([_NODES[a], *ctrl, _NODES[b]], dtype=np.float64), _SAMPLE_MM)
        g.add_branch(a, b, pts, r, branch_id=k, tube=k)
    g.attrs = {"phantom": "vascsim nylon-tube phantom (Wu, Luboz & Krissian 2005, section 3)",
               "frame": "phantom", "box_size_mm": list(BOX_SIZE_MM), "wall_mm": WALL_MM}
    return g.validate()


def phantom_graph() -> VascularGraph:
    """The 17 tubes in the phantom frame (mm, box centre at the origin); a fresh copy."""
    return _phantom_graph_cached().copy()


def truth_graph(orientation=0) -> VascularGraph:
    """The ground-truth graph in the scanner's physical frame for pose ``orientation``."""
    o = _orientation(orientation)
    g = _phantom_graph_cached().transformed(o.matrix)
    g.attrs = {**g.attrs, "frame": "scanner (ITK/LPS mm)", "orientation": o.index,
               "orientation_name": o.name, "rotation": o.matrix.round(12).tolist()}
    return g


def truth_cones(orientation=0):
    """The phantom's tubes as :class:`recon.sweep.RoundCones` in the scanner frame."""
    from .sweep import round_cones_from_graph

    return round_cones_from_graph(_phantom_graph_cached()).transformed(orientation_matrix(orientation))


def truth_sdf(points, orientation=0, *, band_mm: float | None = 4.0) -> np.ndarray:
    """Exact signed distance (mm, negative inside the lumen) of the tubes at ``points``.

    Parameters
    ----------
    points : (m, 3) float, mm, scanner frame of pose ``orientation``.
    band_mm : float or None
        Points farther than this from every tube get ``+band_mm`` (``None``: exact everywhere).
    """
    from .sweep import union_sdf_points

    return union_sdf_points(points, truth_cones(orientation), band_mm=band_mm)


@functools.lru_cache(maxsize=4)
def _truth_mesh_phantom(spacing_mm: float):
    from skimage.measure import marching_cubes

    from .sweep import grid_for_bounds, round_cones_from_graph, union_sdf_grid

    cones = round_cones_from_graph(_phantom_graph_cached())
    lo, hi = cones.bounds()
    shape, sp, origin = grid_for_bounds(lo, hi, spacing_mm=spacing_mm, margin_mm=3 * spacing_mm)
    sdf = union_sdf_grid(cones, shape=shape, spacing=sp, origin=origin, band_mm=3 * spacing_mm)
    verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(sp[2], sp[1], sp[0]))
    v = verts[:, ::-1] + origin
    f = faces.astype(np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:
        f = f[:, ::-1].copy()
    return v, f


def truth_mesh(orientation=0, *, spacing_mm: float = 0.2):
    """A fine triangle mesh of the analytic surface in the scanner frame of ``orientation``.

    Marching cubes of the exact signed distance on a ``spacing_mm`` grid, outward
    normals. At 0.2 mm, 99 % of the vertices lie within 0.005 mm of the analytic
    surface, all within 0.06 mm (the worst in the crotches of joints).

    Returns
    -------
    vertices : (n, 3) float64, mm
    faces : (t, 3) int64
    """
    if not spacing_mm > 0:
        raise InputError(f"spacing_mm={spacing_mm!r}; expected a positive grid step in mm")
    v, f = _truth_mesh_phantom(float(spacing_mm))
    return v @ orientation_matrix(orientation).T, f.copy()


def truth_curvature_rms(graph=None, *, node_margin_mm: float = 1.0, n_theta: int = 256) -> dict:
    """Analytic RMS of the minimal principal curvature kappa1 of the tubes' surface, 1/mm.

    On the wall of a tube of radius r swept along a centerline of curvature k,
    the principal curvatures at angle t around it are 1/r and
    ``k cos t / (1 - r k cos t)`` (the axial one, the smaller, negative on the
    inner side of a bend), and the area element is ``r (1 - r k cos t) dt ds``.
    This integrates kappa1^2 over the walls, leaving out what lies within
    (node radius + ``node_margin_mm``) of an end or joint (the region
    :func:`recon.metrics.curvature_rms` is given as "walls" by the evaluation),
    and, for ``"walls_and_ends"``, adds the hemispherical ends (kappa1 = 1/r on
    2 pi r^2 each). Joints (creases of the union) are left out of both.

    Parameters
    ----------
    graph : VascularGraph, optional (default: :func:`phantom_graph`); constant radius per branch.

    Returns
    -------
    dict with ``walls`` and ``walls_and_ends`` (1/mm), and the areas used (mm^2).
    """
    g = _phantom_graph_cached() if graph is None else graph
    inc = g.incidence()
    nodes, node_r, is_end = [], [], []
    for n, lst in inc.items():
        if len(lst) == 2:
            continue
        nodes.append(g.nodes[n])
        node_r.append(max(float(g.branches[b].radii.max()) for b, _ in lst))
        is_end.append(len(lst) == 1)
    nodes, node_r = np.asarray(nodes).reshape(-1, 3), np.asarray(node_r)
    theta = (np.arange(n_theta) + 0.5) * (2 * np.pi / n_theta)
    num = area = 0.0
    for b in g.branches.values():
        p = b.points
        s = b.arclength()
        r = float(b.radii.mean())
        d1 = np.gradient(p, s, axis=0)
        d2 = np.gradient(d1, s, axis=0)
        k = np.linalg.norm(np.cross(d1, d2), axis=1) / np.maximum(np.linalg.norm(d1, axis=1) ** 3, 1e-12)
        far = (np.all(np.linalg.norm(p[:, None, :] - nodes[None], axis=2) > node_r + node_margin_mm, axis=1)
               if len(nodes) else np.ones(len(p), dtype=bool))
        ds = np.gradient(s)
        c = np.cos(theta)[None, :]
        rk = r * k[:, None]
        num += float(np.sum(far * ds * np.sum((k[:, None] * c) ** 2 / (1 - rk * c), axis=1) * r
                            * (2 * np.pi / n_theta)))
        area += float(np.sum(far * ds) * 2 * np.pi * r)
    caps_num = caps_area = 0.0
    for n, lst in inc.items():
        if len(lst) == 1:
            r = float(g.branches[lst[0][0]].radii.max())
            caps_num += 2 * np.pi        # (1/r)^2 * 2 pi r^2
            caps_area += 2 * np.pi * r * r
    return {"walls": float(np.sqrt(num / area)),
            "walls_and_ends": float(np.sqrt((num + caps_num) / (area + caps_area))),
            "walls_area_mm2": area, "ends_area_mm2": caps_area}


# ----------------------------------------------------------------------------- scan simulator
@dataclass(frozen=True)
class ScanParams:
    """CTA acquisition of the phantom (intensities in HU-like scanner units).

    Attributes
    ----------
    spacing_mm : (x, y, z) voxel size, mm (the paper's 0.6 x 0.6 x 1.25).
    supersample : (x, y, z) sub-samples per voxel for partial volume.
    psf_fwhm_mm : (x, y, z) full width at half maximum of the Gaussian point-spread
        function, mm, applied after the voxel's box average.
    noise_sd : standard deviation of the additive Gaussian noise.
    lumen, gel, wall, air : intensities of contrast-filled tube lumen, silicone
        gel, Plexiglas walls (close to the contrast agent, as the paper notes) and air.
    walls : whether the box walls are in the scan.
    margin_mm : air around the box in the field of view, mm.
    """

    spacing_mm: tuple = (0.6, 0.6, 1.25)
    supersample: tuple = (3, 3, 5)
    psf_fwhm_mm: tuple = (0.7, 0.7, 1.0)
    noise_sd: float = 250.0
    lumen: float = 2850.0
    gel: float = 60.0
    wall: float = 2100.0
    air: float = -1000.0
    walls: bool = True
    margin_mm: float = 3.0

    def __post_init__(self):
        for name in ("spacing_mm", "supersample", "psf_fwhm_mm"):
            v = getattr(self, name)
            if np.shape(v) != (3,):
                raise InputError(f"ScanParams.{name}={v!r}; expected three values (x, y, z)")
        if min(self.spacing_mm) <= 0:
            raise InputError(f"ScanParams.spacing_mm={self.spacing_mm!r}; expected positive sizes")
        if min(self.supersample) < 1 or any(int(s) != s for s in self.supersample):
            raise InputError(f"ScanParams.supersample={self.supersample!r}; expected integers >= 1")
        if min(self.psf_fwhm_mm) < 0 or self.noise_sd < 0:
            raise InputError("ScanParams.psf_fwhm_mm and noise_sd must be >= 0")


@dataclass
class PhantomScan:
    """A simulated CTA volume and its truth.

    Attributes
    ----------
    image : (z, y, x) float32
    spacing : (3,) float64, mm (x, y, z)
    origin : (3,) float64, mm, physical position of voxel (0, 0, 0)
    direction : (3, 3) float64, identity (axis-aligned scanner)
    graph : VascularGraph, truth in the scanner frame
    orientation : Orientation
    seed : int
    params : ScanParams
    lumen_fraction : (z, y, x) float32, partial-volume fraction of lumen (before PSF and noise)
    """

    image: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    graph: VascularGraph
    orientation: Orientation
    seed: int
    params: ScanParams
    lumen_fraction: np.ndarray = field(repr=False, default=None)

    def voxel_centres(self) -> np.ndarray:
        """(z, y, x, 3) float64 physical positions (mm) of the voxel centres."""
        nz, ny, nx = self.image.shape
        zz, yy, xx = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
        idx = np.stack([xx, yy, zz], axis=-1) * self.spacing
        return idx @ self.direction.T + self.origin

    def to_volume(self):
        """The scan as a :class:`recon.volume.Volume` (the image is not copied)."""
        return _to_volume(self)


def _to_volume(scan: PhantomScan):
    from .volume import Volume

    return Volume(scan.image, spacing=tuple(scan.spacing), origin=tuple(scan.origin),
                  direction=scan.direction,
                  source=f"vascsim phantom {scan.orientation.name} seed {scan.seed}")


def _box_sdf(points_phantom: np.ndarray, half) -> np.ndarray:
    q = np.abs(points_phantom) - np.asarray(half)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return outside + np.minimum(q.max(axis=-1), 0.0)


def _sub_offsets(spacing, factors) -> np.ndarray:
    """(m, 3) offsets (mm, x y z) of the sub-sample centres inside one voxel."""
    axes = [((np.arange(f) + 0.5) / f - 0.5) * s for s, f in zip(spacing, factors)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)


def _box_fraction(rot, half, centres, spacing, factors, chunk=40_000) -> np.ndarray:
    """Fraction of each voxel inside the posed box, by supersampling the voxels it cuts."""
    pts = centres.reshape(-1, 3)
    d = _box_sdf(pts @ rot, half)   # rot^T x, row-vector form
    frac = (d <= 0).astype(np.float32)
    half_diag = 0.5 * float(np.linalg.norm(spacing))
    band = np.flatnonzero(np.abs(d) < half_diag)
    offs = _sub_offsets(spacing, factors)
    for i in range(0, band.size, chunk):
        idx = band[i:i + chunk]
        sub = pts[idx, None, :] + offs[None]
        frac[idx] = (_box_sdf(sub @ rot, half) <= 0).mean(axis=1)
    return frac.reshape(centres.shape[:-1])


def _lumen_fraction(cones, shape, spacing, origin, factors) -> np.ndarray:
    """Fraction of each voxel inside the tubes: a fine occupancy grid, box-averaged."""
    from .sweep import union_occupancy_grid

    frac = np.zeros(shape, dtype=np.float32)
    lo, hi = cones.bounds()
    nz, ny, nx = shape
    i0 = np.clip(np.floor((lo - origin) / spacing - 0.5).astype(int), 0, [nx, ny, nz])
    i1 = np.clip(np.ceil((hi - origin) / spacing + 0.5).astype(int) + 1, 0, [nx, ny, nz])
    (x0, y0, z0), (x1, y1, z1) = i0, i1
    if x1 <= x0 or y1 <= y0 or z1 <= z0:
        return frac
    f = np.asarray(factors, dtype=int)
    fine_sp = spacing / f
    fine_origin = origin + np.array([x0, y0, z0]) * spacing - 0.5 * spacing + 0.5 * fine_sp
    fine_shape = ((z1 - z0) * f[2], (y1 - y0) * f[1], (x1 - x0) * f[0])
    occ = union_occupancy_grid(cones, shape=fine_shape, spacing=fine_sp, origin=fine_origin)
    block = occ.reshape(z1 - z0, f[2], y1 - y0, f[1], x1 - x0, f[0]).mean(axis=(1, 3, 5))
    frac[z0:z1, y0:y1, x0:x1] = block
    return frac


def simulate_scan(orientation=0, *, seed: int = 0, params: ScanParams = ScanParams()) -> PhantomScan:
    """Simulate a CTA scan of the phantom in pose ``orientation``.

    Each voxel's value is the mix of lumen, gel, wall and air in its footprint
    (supersampled ``params.supersample`` times per axis; the tubes on an exact
    fine occupancy grid), blurred by the Gaussian point-spread function and
    corrupted by Gaussian noise drawn from ``numpy.random.default_rng(seed)``.
    The field of view holds the whole posed box plus ``margin_mm`` of air.

    Parameters
    ----------
    orientation : int, 0..11 (see :data:`ORIENTATIONS`)
    seed : int
    params : ScanParams

    Returns
    -------
    PhantomScan
    """
    from scipy.ndimage import gaussian_filter

    from .sweep import grid_for_bounds

    o = _orientation(orientation)
    try:
        seed = int(seed)
    except (TypeError, ValueError):
        raise InputError(f"seed={seed!r}; expected an integer") from None
    if seed < 0:
        raise InputError(f"seed={seed}; expected a non-negative integer")
    rot = o.matrix
    half_out = 0.5 * np.asarray(BOX_SIZE_MM)
    half_in = half_out - WALL_MM
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half_out
    posed = corners @ rot.T
    shape, spacing, origin = grid_for_bounds(posed.min(axis=0), posed.max(axis=0),
                                             spacing_mm=params.spacing_mm, margin_mm=params.margin_mm)
    nz, ny, nx = shape
    zz, yy, xx = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    centres = np.stack([xx, yy, zz], axis=-1) * spacing + origin
    del zz, yy, xx
    factors = tuple(int(s) for s in params.supersample)
    f_gel = _box_fraction(rot, half_in, centres, spacing, factors)
    f_box = _box_fraction(rot, half_out, centres, spacing, factors) if params.walls else f_gel
    del centres
    cones = truth_cones(o)
    f_lumen = _lumen_fraction(cones, shape, spacing, origin, factors)
    f_lumen = np.minimum(f_lumen, f_gel)
    image = (params.air * (1.0 - f_box) + params.wall * (f_box - f_gel)
             + params.gel * (f_gel - f_lumen) + params.lumen * f_lumen).astype(np.float32)
    sigma_vox = np.asarray(params.psf_fwhm_mm, dtype=np.float64) / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    sigma_vox = (sigma_vox / spacing)[::-1]
    if np.any(sigma_vox > 0):
        image = gaussian_filter(image, sigma=tuple(sigma_vox), mode="nearest")
    rng = np.random.default_rng(seed)
    if params.noise_sd > 0:
        image += rng.normal(0.0, params.noise_sd, size=image.shape).astype(np.float32)
    graph = truth_graph(o)
    graph.attrs.update({"seed": seed, "scan": {k: (list(v) if isinstance(v, tuple) else v)
                                               for k, v in params.__dict__.items()}})
    return PhantomScan(image=image.astype(np.float32), spacing=spacing, origin=origin,
                       direction=np.eye(3), graph=graph, orientation=o, seed=seed, params=params,
                       lumen_fraction=f_lumen)


def strip_walls(volume, *, air_level: float = -470.0, erode_mm: float = WALL_MM + 1.5,
                bright_level: float = 1350.0, margin_mm: float = 4.0, min_voxels: int = 20):
    """The scan without the box: walls removed by morphology, cropped to the tubes.

    As the paper does for its phantom ("a dilation step followed by an erosion step
    to remove the box walls"), the object that is not air (``> air_level``, holes
    filled) is eroded by ``erode_mm`` (the wall thickness and 1.5 mm of gel), voxels
    outside the eroded object are set to the median of those inside (the gel),
    and the volume is cropped to the bright (``> bright_level``) connected
    regions of at least ``min_voxels`` voxels plus ``margin_mm``. Geometry
    (spacing, origin, direction) is kept, so physical coordinates do not change.

    Parameters
    ----------
    volume : recon.volume.Volume or PhantomScan

    Returns
    -------
    recon.volume.Volume
    """
    from scipy import ndimage as ndi

    from .volume import Volume

    if isinstance(volume, PhantomScan):
        volume = _to_volume(volume)
    img = np.asarray(volume.array, dtype=np.float32)
    sp = np.asarray(volume.spacing, dtype=np.float64)[::-1]
    body = ndi.binary_fill_holes(img > air_level)
    if not body.any():
        raise InputError(f"no voxel above air_level={air_level:g}; expected a scanned object")
    keep = ndi.distance_transform_edt(body, sampling=sp) > erode_mm
    if not keep.any():
        raise InputError(f"erode_mm={erode_mm:g} removes the whole object; expected a thinner wall")
    gel = float(np.median(img[keep]))
    clean = np.where(keep, img, np.float32(gel)).astype(np.float32)
    bright = keep & (clean > bright_level)
    lab, n = ndi.label(bright, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        raise InputError(f"nothing brighter than bright_level={bright_level:g} inside the box")
    sizes = np.bincount(lab.ravel())[1:]
    big = np.isin(lab, 1 + np.flatnonzero(sizes >= min_voxels))
    idx = np.argwhere(big) if big.any() else np.argwhere(bright)
    m = np.ceil(margin_mm / sp).astype(int)
    lo = np.maximum(idx.min(axis=0) - m, 0)
    hi = np.minimum(idx.max(axis=0) + m + 1, img.shape)
    sub = np.ascontiguousarray(clean[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    origin = np.asarray(volume.origin) + np.asarray(volume.direction) @ (lo[::-1] * np.asarray(volume.spacing))
    return Volume(sub, spacing=volume.spacing, origin=origin, direction=volume.direction,
                  source=f"{getattr(volume, 'source', 'array')} (walls stripped, cropped)")


# ----------------------------------------------------------------------------- writing
def _suffix(path) -> str:
    from .volume import WRITE_SUFFIXES, volume_suffix

    s = volume_suffix(path, write=True)
    if s is None:
        raise InputError(f"volume path {str(path)!r} has an unknown extension; expected one of "
                         f"{', '.join(WRITE_SUFFIXES)}")
    return s


def write_volume(scan: PhantomScan, path) -> None:
    """Write the scan's image with its geometry to ``path`` (.nii.gz/.nii/.mha/.nrrd/.npz).

    Through :func:`recon.volume.write_volume` (SimpleITK for image formats; ``.npz``
    holds ``array`` (z, y, x), ``spacing``, ``origin``, ``direction``), via a
    temporary name; missing folders are created.
    """
    from pathlib import Path

    from .volume import write_volume as _write

    path = Path(path)
    _suffix(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write(_to_volume(scan), path)
