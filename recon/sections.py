"""Centerline curves, adaptive cross-section distribution (eq. 4) and up-vector frames (eq. 2).

Paper §2.2.3: the centers of consecutive cross-sections obey

    x[i+1] - x[i] = alpha * ( r[i+1] / (1 + beta*k[i+1]) + r[i] / (1 + beta*k[i]) )

along the centerline's arc length x, with r the radius and k the curvature at x
(linear interpolation of the raw skeleton). With both ends fixed the N equations
are solved together with one free scale of alpha by Broyden's method; if it
does not converge, the final iterate is used (clipped to stay ordered).

Paper §2.2.1: each cross-section carries an up-vector, propagated with minimal
rotation along a branch (double-reflection rotation-minimising frames) and
across joints by eq. (2): the parents' end up-vectors are carried onto the
child's start normal by the minimal rotation between the two tangents and
averaged; an arbitrary perpendicular is taken when the average vanishes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SectionParams", "Curve", "BranchSections", "distribute", "broyden_solve",
           "rotation_minimizing_ups", "minimal_rotation", "propagate_up", "perpendicular"]


@dataclass(frozen=True)
class SectionParams:
    """Parameters of the cross-section distribution.

    alpha : spacing scale of eq. (4) (dimensionless); on a straight tube of radius
        r consecutive sections are ``2 * alpha * r`` apart.
    beta_mm : curvature weight of eq. (4), mm (curvature is in 1/mm).
    max_iter : Broyden iterations before the final iterate is taken.
    smooth_sigma_radii : Gaussian smoothing of the raw centerline before meshing,
        as a multiple of the local mean radius (0 = none); ends stay fixed.
    min_spacing_mm : lower bound of the section spacing.
    min_bend_radii : smallest bend radius of the smoothed centerline, in local vessel radii
        (0 = no limit). A tube bent tighter than its own radius folds onto itself; hand-
        traced skeletons (BraVa's SWC) have such kinks between consecutive points. Where
        the curvature at the vessel's scale exceeds the limit, the centerline is smoothed
        further there, a few passes at most.
    """

    alpha: float = 1.0
    beta_mm: float = 4.0
    max_iter: int = 50
    tol: float = 1e-6
    smooth_sigma_radii: float = 1.0
    min_spacing_mm: float = 0.05
    min_bend_radii: float = 1.5


@dataclass
class BranchSections:
    """Cross-sections of one branch, in the branch's flow direction.

    s : (m,) float64, mm — arc length from the branch's source.
    centers : (m, 3) float64, mm. tangents : (m, 3) unit. ups : (m, 3) unit, ⟂ tangents.
    radii : (m,) float64, mm.
    The first and last sections are at the branch's end nodes; the ones in between
    are the tube's cross-sections of the mesh (joint regions excluded).
    """

    branch_id: int
    s: np.ndarray
    centers: np.ndarray
    tangents: np.ndarray
    ups: np.ndarray
    radii: np.ndarray


class Curve:
    """A centerline as a function of arc length: position, radius, tangent, curvature.

    Built from a polyline ``points (n,3) mm`` with ``radii (n,) mm``; optionally
    smoothed by a Gaussian along the arc (end points kept in place).
    """

    def __init__(self, points, radii, *, smooth_sigma_radii: float = 0.0, closed: bool = False,
                 min_bend_radii: float = 0.0):
        p = np.asarray(points, dtype=np.float64)
        r = np.asarray(radii, dtype=np.float64)
        self.closed = closed
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-12])
        p, r = p[keep], r[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        self.length = float(s[-1])
        # uniform resampling, fine enough for the thinnest part and the smoothing
        rmin = float(r.min())
        h = max(min(rmin * 0.25, self.length / 8.0), self.length / 20000.0, 1e-6)
        n = max(int(np.ceil(self.length / h)) + 1, 5)
        su = np.linspace(0.0, self.length, n)
        pu = np.stack([np.interp(su, s, p[:, k]) for k in range(3)], axis=1)
        ru = np.interp(su, s, r)
        if smooth_sigma_radii > 0 and n > 4:
            from scipy.ndimage import gaussian_filter1d

            sig = smooth_sigma_radii * float(np.mean(ru)) / (su[1] - su[0])
            if sig > 0.3:
                mode = "wrap" if closed else "nearest"
                # "twicing" (2 G - G G): removes voxel-scale noise like G but keeps bends,
                # where plain Gaussian smoothing pulls a curve of radius R in by sigma^2 / 2R
                g1 = gaussian_filter1d(pu, sig, axis=0, mode=mode)
                pf = 2.0 * g1 - gaussian_filter1d(g1, sig, axis=0, mode=mode)
                if not closed:
                    t = su / self.length
                    pf += (1 - t)[:, None] * (pu[0] - pf[0]) + t[:, None] * (pu[-1] - pf[-1])
                pu = pf
                s2 = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pu, axis=0), axis=1))])
                # keep parameter = arc length of the smoothed curve
                self.length = float(s2[-1])
                su = s2
        self.s, self.p, self.r = su, pu, ru
        self._h = max(float(np.median(np.diff(su))), 1e-9)
        # curvature at the scale of the vessel: turning of the tangent over +-r
        # (a raw skeleton's voxel-scale kinks are noise, not geometry)
        self.k = self._scaled_curvature()
        if min_bend_radii > 0 and len(self.s) > 4:
            self._limit_bends(min_bend_radii)

    def _limit_bends(self, c: float, passes: int = 30) -> None:
        """Smooth further where the bend radius is under ``c`` local radii (ends kept)."""
        from scipy.ndimage import gaussian_filter1d, maximum_filter1d

        mode = "wrap" if self.closed else "nearest"
        # A loop shorter than ~2 pi c r (an open chain whose ends nearly meet, a small ring)
        # can never meet the limit: each pass pulls it toward its chord, its samples bunch up
        # and the kernel (r / sample step) grows without bound (a reconstructed skeleton of
        # 18 mm, ends 1.3 mm apart, r 2 mm: a 14.6 PiB kernel). Bend limiting shortens real
        # centerlines by a few per cent (BraVa: at most 5.6 %), so a pass that would take the
        # curve below max_shrink of its length is not applied, and the kernel is kept below
        # twice the curve's sample count.
        max_shrink = 0.85
        length0 = self.length
        for _ in range(passes):
            h = float(np.median(np.diff(self.s)))
            if not h > 0.0:
                break
            sig = min(max(float(np.mean(self.r)) / h, 0.5), 2.0 * len(self.s))
            t = self._tangents_at_samples()
            ds = np.maximum(np.gradient(self.s), 1e-12)
            k = np.linalg.norm(np.gradient(t, axis=0), axis=1) / ds
            k = gaussian_filter1d(k, 0.5 * sig, mode=mode)
            excess = k * self.r * c
            if not self.closed:
                excess[:2] = excess[-2:] = 0.0
            if float(excess.max()) <= 1.0:
                break
            w = maximum_filter1d((excess > 1.0).astype(float), size=int(4 * sig) + 1, mode=mode)
            w = np.clip(gaussian_filter1d(w, sig, mode=mode) * 1.5, 0.0, 1.0)
            if not self.closed:
                w[0] = w[-1] = 0.0
            g = gaussian_filter1d(self.p, sig, axis=0, mode=mode)
            p_new = self.p + w[:, None] * (g - self.p)
            seg = np.linalg.norm(np.diff(p_new, axis=0), axis=1)
            s_new = np.concatenate([[0.0], np.cumsum(seg)])
            if self.closed:
                length = float(s_new[-1] + np.linalg.norm(p_new[0] - p_new[-1]))
            else:
                length = float(s_new[-1])
            if length < max_shrink * length0:
                break
            self.p, self.s, self.length = p_new, s_new, length
            self._h = max(float(np.median(np.diff(self.s))), 1e-9)
        self.k = self._scaled_curvature()

    def _scaled_curvature(self) -> np.ndarray:
        su = self.s
        h = np.maximum(self.r, 2.0 * self._h)
        if self.closed:
            a, b = su - h, su + h
        else:
            a, b = np.clip(su - h, 0, self.length), np.clip(su + h, 0, self.length)
        ta = self.tangent(a, step=h)
        tb = self.tangent(b, step=h)
        ang = np.arccos(np.clip(np.einsum("ij,ij->i", ta, tb), -1.0, 1.0))
        span = np.maximum(b - a, 1e-12)
        return ang / span

    def _tangents_at_samples(self) -> np.ndarray:
        p = self.p
        if self.closed:
            d = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)
        else:
            d = np.gradient(p, axis=0)
        return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)

    def position(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if self.closed:
            x = np.mod(x, self.length)
        return np.stack([np.interp(x, self.s, self.p[:, k]) for k in range(3)], axis=-1)

    def radius(self, x) -> np.ndarray:
        x = np.mod(x, self.length) if self.closed else x
        return np.interp(x, self.s, self.r)

    def curvature(self, x) -> np.ndarray:
        x = np.mod(x, self.length) if self.closed else x
        return np.interp(x, self.s, self.k)

    def tangent(self, x, *, step=None) -> np.ndarray:
        """Unit tangent at arc length(s) x, by central differences over ``step`` mm."""
        x = np.asarray(x, dtype=np.float64)
        h = step if step is not None else 0.5 * np.maximum(self.radius(x), self._h)
        a, b = x - h, x + h
        if not self.closed:
            a, b = np.clip(a, 0, self.length), np.clip(b, 0, self.length)
        d = self.position(b) - self.position(a)
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)


# --------------------------------------------------------------------------- eq. (4)
def broyden_solve(f, x0, *, jac0=None, max_iter=50, tol=1e-8):
    """Broyden's ("good") method for ``f(x) = 0``; returns ``(x, converged, iterations)``.

    ``jac0`` is the initial Jacobian (a scipy.sparse matrix or dense array; a
    forward-difference one when None). The inverse is updated in limited-memory
    form, ``H_k = H_0 + sum u_i v_i^T`` with ``H_0`` a sparse LU factorisation, so
    an iteration costs O(n k). The best iterate is returned when ``max_iter`` is
    reached (the paper relies on Broyden's global convergence and takes it).
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    x = np.array(x0, dtype=np.float64)
    fx = f(x)
    n = len(x)
    if jac0 is None:
        eps = 1e-7 * max(1.0, float(np.abs(x).max()))
        J = np.empty((len(fx), n))
        for j in range(n):
            xp = x.copy()
            xp[j] += eps
            J[:, j] = (f(xp) - fx) / eps
        jac0 = J
    lu = splu(sp.csc_matrix(jac0))
    us: list[np.ndarray] = []
    vs: list[np.ndarray] = []

    def H(z):
        out = lu.solve(z)
        for u, v in zip(us, vs):
            out += u * (v @ z)
        return out

    def HT(z):
        out = lu.solve(z, trans="T")
        for u, v in zip(us, vs):
            out += v * (u @ z)
        return out

    best_x, best_n = x.copy(), float(np.linalg.norm(fx))
    for it in range(1, max_iter + 1):
        if best_n < tol:
            return best_x, True, it - 1
        dx = -H(fx)
        x_new = x + dx
        f_new = f(x_new)
        y = f_new - fx
        Hy = H(y)
        denom = float(dx @ Hy)
        if abs(denom) > 1e-300:
            us.append((dx - Hy) / denom)
            vs.append(HT(dx))
        x, fx = x_new, f_new
        nrm = float(np.linalg.norm(fx))
        if nrm < best_n:
            best_x, best_n = x.copy(), nrm
    return best_x, best_n < tol, max_iter


MAX_SECTIONS = 1_000_000  # cross-sections on one chain; far beyond any vessel at its own scale


def distribute(curve: Curve, a: float, b: float, params: SectionParams) -> tuple[np.ndarray, dict]:
    """Arc lengths of cross-sections on ``[a, b]`` of ``curve`` by eq. (4).

    Returns ``(x, info)`` with ``x (N+1,)`` increasing from a to b (both included)
    and info ``{"converged", "iterations", "alpha_eff"}``. N comes from the
    integral of ``1 / (2 alpha g)``, ``g = r / (1 + beta k)``, which also gives the
    initial iterate; the N equations in the N-1 free centers and the effective
    alpha are then solved by :func:`broyden_solve`.
    """
    import scipy.sparse as sp

    alpha, beta = params.alpha, params.beta_mm
    span = b - a
    if span <= 0:
        return np.array([a, b]), {"converged": True, "iterations": 0, "alpha_eff": alpha}

    def g(x):
        return curve.radius(x) / (1.0 + beta * curve.curvature(x))

    fine = np.linspace(a, b, max(int(span / max(curve._h, 1e-9)) + 2, 16))
    dens = 1.0 / np.maximum(2.0 * alpha * g(fine), params.min_spacing_mm)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(fine))])
    if not cum[-1] <= MAX_SECTIONS:
        # e.g. positions in micrometres and radii in millimetres: eq. (4) would ask for
        # millions of sections and the solve would exhaust memory
        from .errors import MeshError

        raise MeshError(
            f"a centerline of {span:.6g} mm at radius {float(np.min(curve.r)):.3g}-{float(np.max(curve.r)):.3g} mm "
            f"needs {float(cum[-1]):.3g} cross-sections (more than {MAX_SECTIONS}); are its points and radii "
            "in the same unit?")
    n_seg = max(int(np.round(cum[-1])), 1)
    if n_seg == 1:
        return np.array([a, b]), {"converged": True, "iterations": 0,
                                  "alpha_eff": span / float(g(a) + g(b))}
    x_init = np.interp(np.linspace(0, cum[-1], n_seg + 1), cum, fine)
    x_init[0], x_init[-1] = a, b
    gi = g(x_init)
    al0 = span / float(np.sum(gi[1:] + gi[:-1]))

    def F(z):
        x = np.concatenate([[a], z[:-1], [b]])
        gx = g(x)
        return (x[1:] - x[:-1]) - z[-1] * (gx[1:] + gx[:-1])

    # analytic initial Jacobian: bidiagonal in x plus the alpha column
    h = 1e-3 * max(curve._h, 1e-6)
    xi = x_init[1:-1]
    dg = (g(xi + h) - g(xi - h)) / (2 * h)
    m = n_seg - 1
    rows = np.concatenate([np.arange(m), np.arange(1, m + 1), np.arange(n_seg)])
    cols = np.concatenate([np.arange(m), np.arange(m), np.full(n_seg, m)])
    vals = np.concatenate([1.0 - al0 * dg, -1.0 - al0 * dg, -(gi[1:] + gi[:-1])])
    J0 = sp.csc_matrix((vals, (rows, cols)), shape=(n_seg, n_seg))
    z0 = np.concatenate([xi, [al0]])
    z, ok, it = broyden_solve(F, z0, jac0=J0, max_iter=params.max_iter, tol=params.tol * span)
    x = np.concatenate([[a], z[:-1], [b]])
    if not np.all(np.diff(x) > 0):  # final iterate unusable: keep the integral's answer
        x, ok = x_init, False
    return x, {"converged": bool(ok), "iterations": int(it), "alpha_eff": float(z[-1])}


# --------------------------------------------------------------------------- frames
def perpendicular(t) -> np.ndarray:
    """A deterministic unit vector perpendicular to unit ``t``."""
    t = np.asarray(t, dtype=np.float64)
    axis = np.eye(3)[int(np.argmin(np.abs(t)))]
    v = axis - (axis @ t) * t
    return v / np.linalg.norm(v)


def minimal_rotation(v, a, b) -> np.ndarray:
    """Rotate ``v`` by the smallest rotation taking unit ``a`` to unit ``b``."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    c = float(np.clip(a @ b, -1.0, 1.0))
    axis = np.cross(a, b)
    s = float(np.linalg.norm(axis))
    if s < 1e-12:
        if c > 0:
            return np.asarray(v, float).copy()
        # 180 degrees: any axis perpendicular to a
        axis = perpendicular(a)
        s, c = 0.0, -1.0
        k = axis
    else:
        k = axis / s
    v = np.asarray(v, float)
    return v * c + np.cross(k, v) * s + k * (k @ v) * (1 - c)


def _qmul(p, q):
    """Hamilton product of quaternion arrays (..., 4) as (w, x, y, z)."""
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def rotation_minimizing_ups(points, tangents, up0) -> np.ndarray:
    """Up-vectors carried along a sequence of tangents by minimal rotations.

    Each step applies the smallest rotation taking ``tangents[i]`` to
    ``tangents[i+1]`` (discrete parallel transport: a rotation-minimising frame).
    The rotations are composed by a parallel prefix product of quaternions, so the
    whole chain costs O(n log n) vectorised operations. ``points`` is accepted for
    interface symmetry with position-based schemes and not used.
    """
    t = np.asarray(tangents, dtype=np.float64)
    m = len(t)
    u0 = np.asarray(up0, float)
    u0 = u0 - (u0 @ t[0]) * t[0]
    u0 = u0 / np.linalg.norm(u0)
    if m == 1:
        return u0[None, :].copy()
    a, b = t[:-1], t[1:]
    c = np.einsum("ij,ij->i", a, b)
    q = np.concatenate([(1.0 + c)[:, None], np.cross(a, b)], axis=1)
    # antiparallel steps: a half turn about any axis perpendicular to a
    bad = (1.0 + c) < 1e-12
    for i in np.nonzero(bad)[0]:
        q[i] = np.concatenate([[0.0], perpendicular(a[i])])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    # inclusive prefix product Q_i = q_i * q_{i-1} * ... * q_0 (Hillis-Steele scan)
    Q = q.copy()
    shift = 1
    while shift < len(Q):
        Q[shift:] = _qmul(Q[shift:], Q[:-shift])
        shift *= 2
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    # rotate u0 by each Q: v' = v + 2 w (r x v) + 2 r x (r x v)
    w, r = Q[:, :1], Q[:, 1:]
    rv = np.cross(r, u0[None, :])
    ups = np.empty((m, 3))
    ups[0] = u0
    ups[1:] = u0[None, :] + 2 * w * rv + 2 * np.cross(r, rv)
    ups -= np.einsum("ij,ij->i", ups, t)[:, None] * t
    ups /= np.linalg.norm(ups, axis=1, keepdims=True)
    return ups


def propagate_up(parents, t_out, *, eps: float = 1e-3) -> np.ndarray:
    """Eq. (2): the start up-vector of a child branch from its parents' end frames.

    ``parents`` is a list of ``(up_in, n_in)`` with ``n_in`` the parent's end tangent
    (pointing into the joint); ``t_out`` the child's start tangent. Each parent's
    up is carried by the minimal rotation n_in -> t_out, projected on the plane
    normal to t_out; the normalised sum is returned, or a perpendicular of t_out
    when the sum is shorter than ``eps``.
    """
    t_out = np.asarray(t_out, float)
    acc = np.zeros(3)
    for up_in, n_in in parents:
        u = minimal_rotation(up_in, n_in, t_out)
        acc += u - (u @ t_out) * t_out
    n = float(np.linalg.norm(acc))
    if n <= eps * max(len(parents), 1):
        return perpendicular(t_out)
    return acc / n
