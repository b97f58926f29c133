"""Vessel radii by circles grown in the cross-section plane (paper §2.1.4).

At every centerline point, rays leave the point in the plane orthogonal to the
centerline. Along each ray the radial derivative of the segmentation smoothed by a
Gaussian of ``gradient_sd_mm`` (0.4 mm, the paper's derivative-of-Gaussian) is
sampled on a circle of growing radius; the ray's radius is its first *relevant*
local maximum (at least ``relevance`` times the ray's largest value), refined by
``iterations`` bisection steps on the mid-level crossing of the smoothed profile
(which is where the derivative of a smoothed binary edge peaks). The point's radius is the median over the rays
(robust where a circle meets a neighbouring branch), corrected for the inward shift
that the Gaussian gives a curved edge (:func:`_unblur`), and clipped to
``min_mm``..``max_mm`` (0.01..15 mm).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .graph import VascularGraph

__all__ = ["RadiusParams", "estimate_radii", "section_frames", "coverage_from_phi"]


@dataclass(frozen=True)
class RadiusParams:
    """Parameters of the radius estimation (defaults: paper §3.1).

    Attributes
    ----------
    gradient_sd_mm : float
        SD of the Gaussian whose derivative measures the segmentation's edge (paper: 0.4 mm).
    min_mm, max_mm : float
        Radius range (paper: 0.01 and 15 mm).
    iterations : int
        Refinement (bisection) steps of each ray's maximum (paper: 10).
    rays : int
        Rays per cross-section.
    samples : int
        Radii sampled per ray before refinement.
    relevance : float
        A local maximum counts when it is at least this fraction of the ray's largest one.
    blur_correction : bool
        Undo the inward shift of a blurred circular edge (see :func:`_unblur`).
    joint_radii : bool
        Inside a joint, give each branch its own radius (see :func:`_joint_radii`).
    device : str
        Warp device of the smoothing.
    recenter : bool
        Move interior centerline points to the centre of their cross-section (by at most half
        a voxel, only where every ray agrees with the median within 25%), then measure again.
    """

    gradient_sd_mm: float = 0.4
    min_mm: float = 0.01
    max_mm: float = 15.0
    iterations: int = 10
    rays: int = 16
    samples: int = 48
    relevance: float = 0.5
    blur_correction: bool = True
    recenter: bool = True
    joint_radii: bool = True
    device: str = "auto"

    def __post_init__(self):
        if not self.gradient_sd_mm > 0:
            raise InputError(f"radius.gradient_sd_mm={self.gradient_sd_mm}: expected > 0 (mm)")
        if not 0 < self.min_mm < self.max_mm:
            raise InputError(f"radius.min_mm={self.min_mm}, max_mm={self.max_mm}: expected 0 < min < max (mm)")
        if int(self.rays) < 3 or int(self.samples) < 8 or int(self.iterations) < 0:
            raise InputError(f"radius: rays={self.rays} (>= 3), samples={self.samples} (>= 8), "
                             f"iterations={self.iterations} (>= 0) expected")
        if not 0 < self.relevance <= 1:
            raise InputError(f"radius.relevance={self.relevance}: expected 0 < relevance <= 1")


def section_frames(points: np.ndarray):
    """Unit tangents and two unit normals along a polyline.

    Parameters
    ----------
    points : (n, 3) float64, mm

    Returns
    -------
    t, u, v : (n, 3) float64
        Tangent (central differences) and an orthonormal basis ``u, v`` of the normal plane.
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.gradient(p, axis=0) if len(p) > 1 else np.array([[0.0, 0.0, 1.0]])
    n = np.linalg.norm(t, axis=1, keepdims=True)
    t = np.where(n > 0, t / np.maximum(n, 1e-30), np.array([0.0, 0.0, 1.0]))
    ref = np.where(np.abs(t[:, [0]]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    u = np.cross(t, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(t, u)
    return t, u, v


def coverage_from_phi(phi: np.ndarray, spacing_zyx) -> np.ndarray:
    """Partial-volume coverage of the level set's inside, ``(nz, ny, nx) float32`` in [0, 1].

    ``clip(0.5 - phi / w, 0, 1)`` with ``w`` the mean voxel size: the binary image of the
    segmentation with its wall moved to the sub-voxel zero level of ``phi`` (a signed
    distance, mm). With voxels of 1.25 mm a binary wall can be 0.6 mm off; this one is not.
    """
    w = float(np.mean(spacing_zyx))
    out = np.asarray(phi, dtype=np.float32) * np.float32(-1.0 / w)
    out += np.float32(0.5)
    return np.clip(out, 0.0, 1.0, out=out)


def _smoothed_mask(mask, volume, sd_mm, points, reach_mm, device="auto"):
    """The mask smoothed by a Gaussian of ``sd_mm``, valid within ``reach_mm`` of ``points``.

    ``reach_mm`` is per point (``(n,)``). Only the 8^3 blocks that the grown circles can
    reach are smoothed (Warp kernels on a block list); the array is full size, ``lo`` = 0.
    """
    from ._blocks import BS, block_grid_shape, block_list
    from ._warp import get_warp, resolve_device
    from .enhance import gaussian_warp

    wp = get_warp()
    dev = resolve_device(device)
    h = volume.spacing_zyx
    nb = np.array(block_grid_shape(mask.shape))
    idx = np.clip(np.rint(volume.physical_to_zyx(points)).astype(int), 0, np.array(mask.shape) - 1)
    reach = np.broadcast_to(np.asarray(reach_mm, dtype=np.float64), (len(points),)) + 4.0 * sd_mm + float(h.max())
    # per block holding points: the largest reach among them, as a box of blocks
    bid = idx // BS
    key = np.ravel_multi_index(bid.T, nb)
    order = np.argsort(key)
    key_s = key[order]
    starts = np.r_[0, np.nonzero(np.diff(key_s))[0] + 1]
    rmax = np.maximum.reduceat(reach[order], starts)
    ublocks = bid[order[starts]]
    grid = np.zeros(tuple(nb), bool)
    for b, r in zip(ublocks, rmax):
        ext = np.ceil(r / (BS * h)).astype(int)
        lo = np.maximum(b - ext, 0)
        hi = np.minimum(b + ext + 1, nb)
        grid[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
    with wp.ScopedDevice(dev):
        w_m = wp.array(np.ascontiguousarray(mask, dtype=np.float32), dtype=wp.float32)
        out = wp.zeros_like(w_m)
        tmp = wp.zeros_like(w_m)
        gaussian_warp(w_m, sd_mm, h, out=out, tmp=tmp, device=dev, blocks=wp.array(block_list(grid), dtype=wp.vec3i))
        sm = out.numpy()
    return sm, np.zeros(3, int)


def estimate_radii(graph: VascularGraph, mask: np.ndarray, volume, params: RadiusParams = RadiusParams()):
    """Replace every branch's radii by the §2.1.4 estimate (returns a new graph).

    Parameters
    ----------
    graph : VascularGraph
        Centerlines in physical mm; its radii (inscribed spheres) bound the search.
    mask : (nz, ny, nx) bool or float in [0, 1]
        The level-set segmentation on ``volume``'s grid: binary, or its partial-volume
        coverage (:func:`coverage_from_phi`), which places walls between voxel centres.
    volume : recon.volume.Volume

    Returns
    -------
    VascularGraph
        Copy with new radii (and, with ``recenter``, interior points moved to the centre of
        their cross-section); ``branch.attrs["radius_fallback"]`` counts points where no
        ray found an edge (the inscribed-sphere radius is kept there).
    """
    g = graph.copy()
    if not g.branches:
        return g
    p = params
    m = np.asarray(mask)
    h_max = float(np.max(volume.spacing))
    all_pts, all_t, all_rmax, owners, interior = [], [], [], [], []
    for b in g.branches.values():
        t, _u, _v = section_frames(b.points)
        all_pts.append(b.points)
        all_t.append(t)
        all_rmax.append(np.minimum(p.max_mm, 2.0 * np.maximum(b.radii, h_max) + 4 * p.gradient_sd_mm + h_max))
        owners.append((b.id, len(b.points)))
        inner = np.ones(len(b.points), bool)
        inner[[0, -1]] = False
        interior.append(inner)
    P = np.vstack(all_pts)
    T = np.vstack(all_t)
    Rmax = np.concatenate(all_rmax)
    inner = np.concatenate(interior)
    sm, lo = _smoothed_mask(m, volume, p.gradient_sd_mm, P, Rmax + h_max, device=p.device)
    r_ray, D = _ray_radii(P, T, Rmax, sm, lo, volume, p)
    r_ray = _drop_rays_outside(r_ray, P, D, volume)
    if p.recenter:
        # a circle seen from a point offset by e has ray radii R + e . d_k, so the mean of
        # r_k d_k over evenly spread rays is e / 2
        with warnings.catch_warnings():  # points where no ray found an edge (all NaN) fall back below
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(np.where(np.isfinite(r_ray), r_ray, np.nan), axis=1) if r_ray.size else r_ray
        good = np.isfinite(r_ray) & (np.abs(r_ray - med[:, None]) <= 0.25 * med[:, None])
        full = good.all(axis=1) & inner
        off = 2.0 * np.where(good[..., None], r_ray[..., None] * D, 0.0).sum(axis=1) / max(1, r_ray.shape[1])
        n = np.linalg.norm(off, axis=1, keepdims=True)
        off = np.where(n > 0.5 * h_max, off * (0.5 * h_max / np.maximum(n, 1e-30)), off)
        off[~full] = 0.0
        if np.any(off != 0):
            P = P + off
            r_ray, D = _ray_radii(P, T, Rmax, sm, lo, volume, p)
            r_ray = _drop_rays_outside(r_ray, P, D, volume)
    with np.errstate(all="ignore"), warnings.catch_warnings():  # nanmedian warns (warnings.warn) on all-NaN rows
        warnings.simplefilter("ignore", RuntimeWarning)
        r_pt = np.nanmedian(np.where(np.isfinite(r_ray), r_ray, np.nan), axis=1)
    fallback = ~np.isfinite(r_pt)
    start = 0
    for bid, m in owners:
        b = g.branches[bid]
        rp = r_pt[start:start + m]
        fb = fallback[start:start + m]
        b.points = P[start:start + m].copy()
        b.radii = np.clip(np.where(fb, b.radii, rp), p.min_mm, p.max_mm)
        b.attrs["radius_fallback"] = int(fb.sum())
        start += m
    if p.joint_radii:
        _joint_radii(g)
    return g


def _joint_radii(g: VascularGraph) -> None:
    """Radii inside a joint are the branch's own, not those of the vessels around it (in place).

    Near a joint the grown circles also meet the other branches and their median
    radius swells. A branch's points closer to the joint than the largest (median)
    radius of the *other* branches there lie inside those vessels; they keep the
    radius of the branch's nearest point outside. A branch lying wholly inside (a short
    piece between close joints) takes its own median radius.
    """
    body = {bid: float(np.median(b.radii)) for bid, b in g.branches.items()}
    inc: dict[int, list[int]] = {}
    for b in g.branches.values():
        inc.setdefault(b.source, []).append(b.id)
        inc.setdefault(b.target, []).append(b.id)
    for b in g.branches.values():
        inside = np.zeros(len(b.points), bool)
        for n in {b.source, b.target}:
            others = [i for i in inc[n] if i != b.id]
            if len(inc[n]) < 3 or not others:
                continue
            rho = max(body[i] for i in others)
            inside |= np.linalg.norm(b.points - g.nodes[n], axis=1) < rho
        if not inside.any():
            continue
        if inside.all():
            b.radii = np.full(len(b.radii), body[b.id])
            continue
        out = np.nonzero(~inside)[0]
        idx = np.arange(len(b.radii))
        pos = np.searchsorted(out, idx)
        left = out[np.clip(pos - 1, 0, len(out) - 1)]
        right = out[np.clip(pos, 0, len(out) - 1)]
        near = np.where(np.abs(idx - left) <= np.abs(right - idx), left, right)
        r = b.radii.copy()
        r[inside] = b.radii[near[inside]]
        b.radii = r


def _ray_directions(T, rays):
    ang = np.linspace(0.0, 2 * math.pi, int(rays), endpoint=False)
    _t, U, V = _frames_from_tangents(T)
    return np.cos(ang)[None, :, None] * U[:, None, :] + np.sin(ang)[None, :, None] * V[:, None, :]  # (n, K, 3)


def _ray_radii(P, T, Rmax, sm, lo, volume, p):
    """Per-ray radii ``(n, K)`` (NaN where no relevant edge) and ray directions ``(n, K, 3)``.

    A Warp kernel follows each ray (:mod:`recon._radius_kernels`);
    :func:`_ray_radii_numpy` is its NumPy reference.
    """
    from . import _radius_kernels as K
    from ._warp import get_warp, launch, resolve_device

    wp = get_warp()
    dev = resolve_device(p.device)
    D = _ray_directions(T, p.rays)
    n, k = D.shape[:2]
    origins = (volume.physical_to_zyx(P) - lo[None, :]).astype(np.float32)
    dirs = volume.vector_to_zyx(D.reshape(-1, 3)).astype(np.float32)
    with wp.ScopedDevice(dev):
        w_sm = wp.array(np.ascontiguousarray(sm, dtype=np.float32), dtype=wp.float32)
        out = wp.zeros(n * k, dtype=wp.float32)
        launch(K.ray_radii, n * k, [w_sm, wp.array(origins, dtype=wp.vec3), wp.array(dirs, dtype=wp.vec3),
                                    wp.array(Rmax.astype(np.float32), dtype=wp.float32), int(k), int(p.samples),
                                    float(p.relevance), int(p.iterations), out], dev, align=1)
        r = out.numpy().astype(np.float64).reshape(n, k)
    r = np.where(r >= 0, r, np.nan)
    if p.blur_correction:
        r = _unblur(r, p.gradient_sd_mm)
    return r, D


def _drop_rays_outside(r, P, D, volume):
    """NaN for the rays whose edge lies outside the scanned box (beyond half a voxel past the
    border voxels). There the data is the border slice repeated (the smoothed mask is sampled
    with the nearest value): a vessel cut obliquely by the border looks like a prism, and a
    section plane through it finds a wall where there is no data."""
    q = P[:, None, :] + np.where(np.isfinite(r), r, 0.0)[..., None] * D
    zyx = volume.physical_to_zyx(q.reshape(-1, 3)).reshape(q.shape)
    n = np.asarray(volume.shape, float)
    out = np.any((zyx < -0.5) | (zyx > n - 0.5), axis=-1)
    return np.where(out, np.nan, r)


def _ray_radii_numpy(P, T, Rmax, sm, lo, volume, p):
    """NumPy reference of :func:`_ray_radii` (``scipy.ndimage.map_coordinates``, order 1)."""
    from scipy.ndimage import map_coordinates

    J = int(p.samples)
    D = _ray_directions(T, p.rays)
    ang = np.zeros(D.shape[1])

    def sample(radii):
        """Smoothed mask at P + radii * D; radii (n, K, m) -> (n, K, m), in chunks of points."""
        out = np.empty(radii.shape, np.float32)
        per = max(1, 1_000_000 // (radii.shape[1] * radii.shape[2]))
        for s0 in range(0, len(P), per):
            s1 = min(len(P), s0 + per)
            q = P[s0:s1, None, None, :] + radii[s0:s1, ..., None] * D[s0:s1, :, None, :]
            zyx = volume.physical_to_zyx(q.reshape(-1, 3)) - lo[None, :]
            vals = map_coordinates(sm, zyx.T, order=1, mode="nearest", prefilter=False)
            out[s0:s1] = vals.reshape(radii[s0:s1].shape)
        return out

    K = len(ang)
    frac = np.linspace(0.0, 1.0, J)
    r = Rmax[:, None, None] * frac[None, None, :] * np.ones((1, K, 1))  # (n, K, J)
    step = Rmax / (J - 1)
    S = sample(r)
    G = np.zeros_like(S)
    G[:, :, 1:-1] = -(S[:, :, 2:] - S[:, :, :-2]) / (2 * step[:, None, None])
    # first relevant local maximum of the radial derivative per ray
    gmax = G.max(axis=2, keepdims=True)
    is_max = np.zeros_like(G, dtype=bool)
    is_max[:, :, 1:-1] = (G[:, :, 1:-1] >= G[:, :, :-2]) & (G[:, :, 1:-1] > G[:, :, 2:])
    relevant = is_max & (G >= p.relevance * gmax) & (gmax > 0)
    has = relevant.any(axis=2)
    j = np.where(has, np.argmax(relevant, axis=2), 0)
    rj = np.take_along_axis(r, j[..., None], axis=2)[..., 0]
    # refinement: the maximum of the derivative of a smoothed binary edge is where the
    # profile crosses the middle of its inside and outside levels; linear interpolation
    # places that crossing to second order (it would place the derivative's maximum only
    # to the grid), so the bracket [r_j - 2 step, r_j + 2 step] is bisected on the crossing.
    jj = np.arange(J)[None, None, :]
    s_in = np.where(jj <= j[..., None] - 2, S, -np.inf).max(axis=2)
    s_in = np.where(np.isfinite(s_in), s_in, S[:, :, 0])
    s_out = np.where(jj >= j[..., None] + 2, S, np.inf).min(axis=2)
    s_out = np.where(np.isfinite(s_out), s_out, S[:, :, -1])
    mid = 0.5 * (s_in + s_out)
    a = np.maximum(rj - 2 * step[:, None], 0.0)
    c = rj + 2 * step[:, None]
    for _ in range(max(1, int(p.iterations))):
        x = 0.5 * (a + c)
        above = sample(x[..., None])[..., 0] > mid  # still inside
        a = np.where(above, x, a)
        c = np.where(above, c, x)
    r_ray = np.where(has, 0.5 * (a + c), np.nan)
    if p.blur_correction:
        r_ray = _unblur(r_ray, p.gradient_sd_mm)
    return r_ray, D


def _frames_from_tangents(t):
    ref = np.where(np.abs(t[:, [0]]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    u = np.cross(t, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(t, u)
    return t, u, v


# r*(R) / sd for R / sd = geomspace(0.3, 80, 48): the mid-level crossing of a disk of
# radius R blurred by a 2-D Gaussian of SD sd, i.e. the root of
# rice.cdf(R / sd, b) = rice.cdf(R / sd, 0) / 2 (scipy.stats; the test suite recomputes it)
_UNBLUR_R = np.geomspace(0.3, 80.0, 48)
_UNBLUR_RSTAR = np.array([
    1.190745, 1.194354, 1.198950, 1.204808, 1.212286, 1.221846, 1.234094, 1.249821, 1.270078, 1.296256,
    1.330220, 1.374472, 1.432361, 1.508329, 1.608100, 1.738655, 1.907712, 2.122501, 2.388135, 2.706573,
    3.077258, 3.499358, 3.974128, 4.505838, 5.101219, 5.768580, 6.517393, 7.358288, 8.303184, 9.365463,
    10.560160, 11.904182, 13.416540, 15.118628, 17.034519, 19.191312, 21.619509, 24.353451, 27.431802,
    30.898099, 34.801363, 39.196794, 44.146554, 49.720643, 55.997892, 63.067074, 71.028164, 79.993750])


def _unblur(r_star, sd):
    """True radius of a disk whose Gaussian-blurred edge (SD ``sd``) crosses mid-level at ``r_star``.

    Blurring a disk of radius ``R`` moves its mid-level (and its steepest point) inward by
    about ``sd^2 / (2 R)``: the smoothed binary image is
    ``S(r) = P(|c + X| < R)``, ``X ~ N(0, sd^2 I_2)``, ``|c| = r`` (a Rice distribution), and
    ``r*`` solves ``S(r*) = S(0) / 2``. The table of ``r*(R)`` is monotone; it is inverted by
    interpolation. ``r* < 1.19 sd`` (a vessel thinner than the blur) maps to ``0.3 sd``.
    """
    x = np.asarray(r_star, dtype=np.float64) / sd
    big = x > _UNBLUR_RSTAR[-1]
    out = np.interp(x, _UNBLUR_RSTAR, _UNBLUR_R) * sd
    return np.where(big, r_star + sd * sd / (2.0 * np.maximum(r_star, 1e-12)), out)
