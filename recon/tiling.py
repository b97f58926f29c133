"""The quad base mesh (level L0) of a vascular graph: TileTree, TileTrivially and TileJoint.

Paper §2.2. Each vessel is cut into *chains*: maximal runs of branches through
monofurcations (nodes with one branch in and one out that do not turn sharply).
Along a chain, square cross-sections (the "described squares" of the paper,
oriented by the propagated up-vector) sit at the arc lengths of eq. (4), and
consecutive squares are joined by four quads (TileTrivially). A chain ends at a
graph end (closed by a cap quad, or left open), or at a joint.

Joints (TileJoint). The paper joins each daughter's first square to the trunk's
end segments by recursive polygon patches (end-segment grouping,
adjacent-quadrant grouping, base polygons of up to 12 edges). We build the same
kind of patch in one robust step: the end square of every branch at the joint is
pushed out along its own centerline until it lies strictly outside every other
branch's square (so each square is a face of the convex hull of all of them);
the joint patch is then the convex hull of those squares with the squares
removed, its coplanar triangles merged into planar polygons. A daughter is
thereby joined to every trunk side it faces (both end segments, and two adjacent
quadrants when it lies near their boundary — the two groupings of the paper),
whatever the branching angle, forward or backward, and however many branches
meet. Joints that need more room than a short branch between them allows are
merged into one cluster and patched together. Watertightness, manifoldness and
genus (= independent cycles of the graph) follow by construction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import MeshError
from .graph import VascularGraph
from .sections import (BranchSections, Curve, SectionParams, distribute, minimal_rotation,
                       perpendicular, propagate_up, rotation_minimizing_ups)

__all__ = ["TilingParams", "BaseMesh", "tile_graph", "square_scale", "select_trunk"]


def _bspline_refine_closed(poly: np.ndarray) -> np.ndarray:
    """One step of cubic B-spline (Catmull-Clark on a regular tube) subdivision of a closed polygon."""
    nxt = np.roll(poly, -1, axis=0)
    prv = np.roll(poly, 1, axis=0)
    edge = 0.5 * (poly + nxt)
    vert = 0.125 * prv + 0.75 * poly + 0.125 * nxt
    out = np.empty((2 * len(poly), poly.shape[1]))
    out[0::2] = vert
    out[1::2] = edge
    return out


def square_scale(level: int = 2) -> float:
    """Half-side of the L0 square, in radii, so that a straight tube meshed at ``level``
    has mean surface-to-axis distance equal to the radius.

    On a straight tube with evenly spaced sections, Catmull-Clark acts on each
    cross-section as cubic B-spline subdivision of the square, so the factor is that
    of the square's ``level``-times refined polygon (perimeter-averaged distance).
    ``level`` >= 8 stands for the limit surface.
    """
    sq = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    poly = sq
    for _ in range(max(int(level), 0)):
        poly = _bspline_refine_closed(poly)
    a, b = poly, np.roll(poly, -1, axis=0)
    t = np.linspace(0, 1, 64, endpoint=False)[None, :, None]
    pts = a[:, None, :] * (1 - t) + b[:, None, :] * t
    w = np.linalg.norm(b - a, axis=1)[:, None] * np.ones(t.shape[1])[None, :]
    mean = float((np.linalg.norm(pts, axis=2) * w).sum() / w.sum())
    return 1.0 / mean


@dataclass(frozen=True)
class TilingParams:
    """Parameters of the base mesh.

    sections : the eq. (4) distribution and centerline smoothing.
    design_level : subdivision level whose mean radius matches the skeleton radius.
    max_bend_deg : a monofurcation turning more than this is patched as a joint.
    joint_margin : clearance between a joint's squares and the other squares' planes,
        as a fraction of the corner radius.
    trunk_lambda : lambda of eq. (3).
    round_caps, cap_rings : close graph ends with a dome of extra rings ((offset, size) in
        radii past the end node) that subdivides to a hemisphere of the end radius (within
        2 % RMS at L2), like the round end of a capsule; False gives a flat cap at the node.
    interpolate_centers : move the section centres so that the subdivided surface's axis
        passes through them (Catmull-Clark pulls a bent tube toward its centre of
        curvature by about s^2 / (6 R) for sections s apart on a bend of radius R).
    bifurcation_template : a joint of three branches gets the paper's bifurcation tiling: two
        hexagons over and under the bifurcation plane, two quads on its flanks and one saddle
        quad in the crotch (see :func:`_solve_template`), wherever it needs no more room than
        the convex-hull joint, and wherever the hull cannot separate the squares at all (two
        daughters that run side by side, as the iliac arteries leave the aorta) rather than
        merging the joint with its neighbours. Its saddle follows the crotch where the hull
        spans a convex web.
    side_windows : a small side branch leaving a vessel that goes straight on through the
        node (the renal or intercostal arteries of an aorta) grows out of one quad of the
        through-going tube (a "window") instead of a joint patch: the tube keeps its own
        sections across the node, so joints a few radii apart along a wide vessel need no
        room between them (see :func:`_find_windows`).
    window_inset : a window wider than this many times the side's square corner radius gets
        an inset quad of that size in its own plane (4 more quads) for the side to start from.
    side_max_ratio : largest side / through-vessel radius ratio that gets a window.
    side_min_angle_deg : smallest angle between a window's side branch and the
        through-going vessel.
    funnel_max_offset_radii : a funnel joint's branch ends sit at most this many square corner
        radii from the joint (0 = the separation solve's offsets, which can span most of a
        chain where branch ends never separate).
    fit_to_lumen : refit each inner cross-section of a tube to the union of round cones of its
        own raw centerline samples (the traced lumen): in the section's plane, the circle
        through the lumen's boundary along 8 rays (least squares) gives the section's centre
        and radius. The smoothing and bend limiting that keep the sweep from folding pull a
        tight bend's centreline inward by several radii (a carotid siphon traced with 40-130
        degree turns between samples 1.3-4 mm apart at r 2 mm: 4.9 mm); the section planes stay
        those of the smoothed curve, so the refit moves centres within their planes only.
    fit_max_shift_radii : the refit moves a centre by at most this many radii (a bend limited
        to ``min_bend_radii`` = 1.5 radii stays fold-free for a shift of 0.5 radii) and scales
        a radius by 1/1.5 to 1.5 at most.
    """

    sections: SectionParams = field(default_factory=SectionParams)
    design_level: int = 2
    max_bend_deg: float = 50.0
    joint_margin: float = 0.01
    trunk_lambda: float = 0.5
    max_joint_iter: int = 400
    interpolate_centers: bool = True
    round_caps: bool = True
    cap_rings: tuple = ((0.42, 0.92), (0.98, 0.58))
    bifurcation_template: bool = True
    side_windows: bool = True
    window_inset: float = 1.3
    side_max_ratio: float = 0.6
    side_min_angle_deg: float = 25.0
    funnel_max_offset_radii: float = 3.0
    fit_to_lumen: bool = False
    fit_max_shift_radii: float = 0.5


@dataclass
class BaseMesh:
    """The L0 mesh: tube quads (array) and the other polygons (caps, joint patches)."""

    vertices: np.ndarray
    quads: np.ndarray  # (q, 4) tube quads
    quad_branch: np.ndarray  # (q,)
    polys: list  # caps, loop closures and joint polygons
    poly_branch: np.ndarray
    poly_node: np.ndarray
    sections: dict
    boundary_loops: int
    info: dict

    @property
    def faces(self) -> list:
        return list(self.quads) + list(self.polys)

    @property
    def face_branch(self) -> np.ndarray:
        return np.concatenate([self.quad_branch, self.poly_branch])

    @property
    def face_node(self) -> np.ndarray:
        return np.concatenate([np.full(len(self.quads), -1, np.int64), self.poly_node])

    def to_polymesh(self):
        from .polymesh import PolyMesh

        counts = np.concatenate([np.full(len(self.quads), 4, np.int64),
                                 np.array([len(p) for p in self.polys], np.int64)])
        idx = [self.quads.reshape(-1)] + [np.asarray(p, np.int64) for p in self.polys]
        return PolyMesh(self.vertices, counts, np.concatenate(idx), face_branch=self.face_branch,
                        face_node=self.face_node)


# --------------------------------------------------------------------------- chains
@dataclass
class _Piece:
    branch: int
    forward: bool
    s0: float = 0.0  # arc range on the chain curve
    s1: float = 0.0


@dataclass
class _Chain:
    pieces: list
    start: int  # node id (graph node at chain start)
    end: int
    closed: bool = False
    curve: Curve | None = None
    d0: float = 0.0  # joint offsets at start/end
    d1: float = 0.0
    x: np.ndarray | None = None
    centers: np.ndarray | None = None
    tangents: np.ndarray | None = None
    ups: np.ndarray | None = None
    radii: np.ndarray | None = None
    ring: np.ndarray | None = None  # (m, 4) vertex ids


def _end_dir(graph: VascularGraph, bid: int, end: int) -> np.ndarray:
    """Unit direction of branch ``bid`` leaving its node at ``end`` (0 source, -1 target)."""
    b = graph.branches[bid]
    p = b.points if end == 0 else b.points[::-1]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    reach = min(max(float(b.radii.mean()) * 1.5, 1e-9), s[-1])
    q = np.array([np.interp(reach, s, p[:, k]) for k in range(3)])
    d = q - p[0]
    n = np.linalg.norm(d)
    return d / n if n > 0 else np.array([1.0, 0, 0])


def _find_windows(graph: VascularGraph, params: TilingParams, excluded=frozenset()) -> dict:
    """Nodes where one small side branch leaves a vessel that goes straight on.

    A node of three branch ends qualifies when two of them continue each other (turning
    less than ``max_bend_deg``), the third is at most ``side_max_ratio`` of their radius
    (medians of the branches) and leaves at least ``side_min_angle_deg`` away from the
    through-going axis. Returns ``{node: {"trunk": (end_a, end_b), "side": end}}``
    with ends as ``(branch id, 0 | -1)`` of :meth:`VascularGraph.incidence`.
    """
    if not params.side_windows:
        return {}
    inc = graph.incidence()
    cos_lim = np.cos(np.radians(params.max_bend_deg))
    sin_min = np.sin(np.radians(params.side_min_angle_deg))
    out = {}
    for n, ends in inc.items():
        if len(ends) != 3 or n in excluded or len({b for b, _ in ends}) != 3:
            continue
        dirs = [_end_dir(graph, *e) for e in ends]
        rmed = [float(np.median(graph.branches[b].radii)) for b, _ in ends]
        best = None
        for i in range(3):
            for j in range(i + 1, 3):
                c = -float(dirs[i] @ dirs[j])
                if c >= cos_lim and (best is None or c > best[0]):
                    best = (c, i, j)
        if best is None:
            continue
        _, i, j = best
        k = 3 - i - j
        axis = dirs[j] - dirs[i]
        axis /= max(np.linalg.norm(axis), 1e-300)
        sin_side = float(np.sqrt(max(0.0, 1.0 - float(dirs[k] @ axis) ** 2)))
        if rmed[k] <= params.side_max_ratio * min(rmed[i], rmed[j]) and sin_side >= sin_min:
            out[n] = {"trunk": (ends[i], ends[j]), "side": ends[k]}
    return out


def _build_chains(graph: VascularGraph, params: TilingParams, windows=None):
    windows = windows or {}
    inc = graph.incidence()
    passthrough = set()
    partner: dict = {}  # (node, arriving end) -> leaving end, at window nodes
    for n, w in windows.items():
        a, b = w["trunk"]
        partner[(n, a)], partner[(n, b)] = b, a
        passthrough.add(n)
    cos_lim = np.cos(np.radians(params.max_bend_deg))
    for n, ends in inc.items():
        if len(ends) != 2:
            continue
        d0 = _end_dir(graph, *ends[0])
        d1 = _end_dir(graph, *ends[1])
        # straight continuation: d1 == -d0
        if float(-d0 @ d1) >= cos_lim:
            passthrough.add(n)
    used: set[tuple[int, int]] = set()
    chains: list[_Chain] = []

    def walk(node, bid, end):
        pieces = []
        cur_b, cur_end = bid, end
        while True:
            used.add((cur_b, 0))
            used.add((cur_b, -1))
            b = graph.branches[cur_b]
            pieces.append(_Piece(cur_b, cur_end == 0))
            far = b.target if cur_end == 0 else b.source
            if far not in passthrough:
                return pieces, far
            arrive = (cur_b, -1 if cur_end == 0 else 0)
            if far in windows:
                nxt = [partner[(far, arrive)]] if (far, arrive) in partner else []
                nxt = [e for e in nxt if e not in used]
            else:
                nxt = [e for e in inc[far] if e not in used]
            if not nxt:  # back at the start of a closed loop, or a window's side end
                return pieces, far
            cur_b, cur_end = nxt[0]

    # window side branches first, so that each starts at its window
    for n in sorted(windows):
        e = windows[n]["side"]
        if e not in used:
            pieces, far = walk(n, *e)
            chains.append(_Chain(pieces, n, far))
    for n in sorted(inc):
        if n in passthrough:
            continue
        for (bid, end) in inc[n]:
            if (bid, end) in used:
                continue
            pieces, far = walk(n, bid, end)
            chains.append(_Chain(pieces, n, far))
    # pure cycles through pass-through nodes only
    for n in sorted(passthrough):
        for (bid, end) in inc[n]:
            if (bid, end) in used:
                continue
            pieces, far = walk(n, bid, end)
            chains.append(_Chain(pieces, n, far, closed=True))
    return chains, passthrough


def _chain_curve(graph: VascularGraph, ch: _Chain, params: TilingParams) -> Curve:
    pts, rad, bounds = [], [], [0.0]
    for pc in ch.pieces:
        b = graph.branches[pc.branch]
        p = b.points if pc.forward else b.points[::-1]
        r = b.radii if pc.forward else b.radii[::-1]
        if pts:
            p, r = p[1:], r[1:]
        pts.append(p)
        rad.append(r)
        bounds.append(bounds[-1] + b.length)
    P = np.concatenate(pts)
    R = np.concatenate(rad)
    if ch.closed:
        P, R = P[:-1], R[:-1]
    curve = Curve(P, R, smooth_sigma_radii=params.sections.smooth_sigma_radii, closed=ch.closed,
                  min_bend_radii=params.sections.min_bend_radii)
    if ch.closed:
        # closed curve: the resampled polyline does not repeat its first point
        curve.length = float(curve.s[-1] + np.linalg.norm(curve.p[0] - curve.p[-1]))
    raw_total = bounds[-1]
    f = curve.length / raw_total if raw_total > 0 else 1.0
    for pc, s0, s1 in zip(ch.pieces, bounds[:-1], bounds[1:]):
        pc.s0, pc.s1 = s0 * f, s1 * f
    return curve


def _closed_curve_fix(curve: Curve) -> None:
    """Make a closed Curve's samples periodic (append the first sample at s = length)."""
    curve.s = np.concatenate([curve.s, [curve.length]])
    curve.p = np.concatenate([curve.p, curve.p[:1]])
    curve.r = np.concatenate([curve.r, curve.r[:1]])
    curve.k = np.concatenate([curve.k, curve.k[:1]])


# --------------------------------------------------------------------------- joints
def _side_geom(ch: _Chain, side: int, d):
    """Center, outward tangent (away from the joint) and radius at offset d from a chain side."""
    c = ch.curve
    if side == 0:
        x = d
        return c.position(x), c.tangent(x), c.radius(x)
    x = c.length - d
    return c.position(x), -c.tangent(x), c.radius(x)


def _solve_offsets(sides, chains, K, params: TilingParams, samples: int = 160):
    """Offsets d for the chain sides meeting at one joint (cluster) so that every square is
    strictly outside the other squares' half-spaces. Returns (d, ok).

    Square i (centre C_i, outward tangent T_i, corner radius rho_i) must have every
    other square's corner circle behind its plane:
    ``(C_j - C_i) . T_i + rho_j sqrt(1 - (T_i . T_j)^2) + margin < 0``. Offsets grow
    until that holds (bounded by 95 % of each chain's length); the geometry of each
    side is tabulated once and interpolated, so iterations are vectorised.
    """
    k = len(sides)
    dmax = np.array([0.95 * chains[ci].curve.length for ci, _ in sides])
    u = np.linspace(0.0, 1.0, samples)
    P = np.empty((k, samples, 3))
    T = np.empty((k, samples, 3))
    R = np.empty((k, samples))
    for i, (ci, side) in enumerate(sides):
        P[i], T[i], R[i] = _side_geom(chains[ci], side, u * dmax[i])
    rows = np.arange(k)

    def at(d):
        f = np.clip(d / np.maximum(dmax, 1e-300), 0, 1) * (samples - 1)
        i0 = np.minimum(f.astype(np.int64), samples - 2)
        w = (f - i0)[:, None]
        C = P[rows, i0] * (1 - w) + P[rows, i0 + 1] * w
        Tt = T[rows, i0] * (1 - w) + T[rows, i0 + 1] * w
        Tt /= np.linalg.norm(Tt, axis=1, keepdims=True)
        r = R[rows, i0] * (1 - w[:, 0]) + R[rows, i0 + 1] * w[:, 0]
        return C, Tt, r

    d = np.minimum(0.25 * R[:, 0], dmax)
    ok = False
    for _ in range(params.max_joint_iter):
        C, Tt, r = at(d)
        rho = K * np.sqrt(2.0) * r
        cos = np.clip(Tt @ Tt.T, -1, 1)
        proj = np.einsum("ijk,ik->ij", C[None, :, :] - C[:, None, :], Tt)
        viol = proj + rho[None, :] * np.sqrt(1 - cos ** 2) + params.joint_margin * (rho[:, None] + rho[None, :])
        np.fill_diagonal(viol, -np.inf)
        worst = viol.max(axis=1)
        if np.all(worst < 0):
            ok = True
            break
        step = np.where(worst >= 0, 1.3 * worst + 0.02 * rho, 0.0)
        d_new = np.minimum(d + step, dmax)
        if np.all(d_new == d):
            break
        d = d_new
    return d, ok


def _distribute(ch: _Chain, a: float, b: float, sp: SectionParams):
    """:func:`distribute` on a chain, its errors naming the chain's first branch."""
    try:
        return distribute(ch.curve, a, b, sp)
    except MeshError as e:
        raise MeshError(f"branch {ch.pieces[0].branch}: {e}") from None


def _lies_inside(ch: _Chain, others: list) -> bool:
    """Whether the whole centerline of chain ``ch`` lies inside the tubes of ``others``
    (sampled at a quarter of the thinnest radius; a point is inside a tube when it is
    within the local radius of one of its centerline samples, plus half a sample step)."""
    def samples(c):
        rmin = float(np.min(c.radius(np.linspace(0.0, c.length, 33))))
        n = int(np.clip(np.ceil(c.length / max(0.25 * rmin, 1e-9)), 8, 2000)) + 1
        u = np.linspace(0.0, c.length, n)
        return c.position(u), c.radius(u), c.length / (n - 1)

    P, _, _ = samples(ch.curve)
    best = np.full(len(P), np.inf)
    for o in others:
        Q, R, h = samples(o.curve)
        for i0 in range(0, len(Q), 512):
            q, rr = Q[i0:i0 + 512], R[i0:i0 + 512]
            dist = np.linalg.norm(P[:, None, :] - q[None, :, :], axis=2) - rr[None, :] - 0.5 * h
            best = np.minimum(best, dist.min(axis=1))
    return bool(np.all(best <= 0.0))


def _solve_template(sides, chains, K, samples: int = 160):
    """Offsets and bifurcation frame for a three-branch joint tiled by the fixed template.

    The two sides whose outward tangents are closest are the daughters, the third the
    trunk. Daughter squares go where the daughters' centres are apart by 1.15 times the
    sum of the squares' half-sides across the trunk axis (so the saddle quad between their
    facing edges is not folded); the trunk square goes where both daughters' corner circles
    are strictly on the joint side of its plane. Returns None when that needs more than
    90 % of a chain, else ``{"sides", "d", "roles": (trunk, a, b), "s", "n"}`` with ``s``
    from daughter b to daughter a across the trunk axis and ``n = T_trunk x s``.
    """
    geo = [_side_geom(chains[ci], side, 0.0) for ci, side in sides]
    T0 = np.array([g[1] for g in geo])
    cos = T0 @ T0.T
    np.fill_diagonal(cos, -2.0)
    ia, ib = np.unravel_index(int(np.argmax(cos)), cos.shape)
    it = 3 - ia - ib
    ct, st = sides[it]
    tt = -geo[it][1]  # trunk axis pointing into the daughters
    dmax = np.array([0.9 * chains[ci].curve.length for ci, _ in sides])
    u = np.linspace(0.0, 1.0, samples)
    A = _side_geom(chains[sides[ia][0]], sides[ia][1], u * min(dmax[ia], dmax[ib]))
    B = _side_geom(chains[sides[ib][0]], sides[ib][1], u * min(dmax[ia], dmax[ib]))
    rel = A[0] - B[0]
    perp = rel - (rel @ tt)[:, None] * tt
    sep = np.linalg.norm(perp, axis=1)
    need = 1.15 * K * (A[2] + B[2])
    okd = np.nonzero(sep >= need)[0]
    if not len(okd):
        return None
    k = int(okd[0])
    dd = float(u[k] * min(dmax[ia], dmax[ib]))
    s_dir = perp[k] / sep[k]
    n_dir = np.cross(tt, s_dir)
    n_dir /= np.linalg.norm(n_dir)
    # trunk: both daughter squares' corner circles in front of (below) the trunk square
    Ct, Tt, Rt = _side_geom(chains[ct], st, u * dmax[it])
    worst = np.full(samples, -np.inf)
    for c, t, r in ((A[0][k], A[1][k], A[2][k]), (B[0][k], B[1][k], B[2][k])):
        rho = K * np.sqrt(2.0) * r
        ext = rho * np.sqrt(np.clip(1.0 - (Tt @ t) ** 2, 0.0, 1.0))
        worst = np.maximum(worst, np.einsum("ij,ij->i", c[None, :] - Ct, Tt) + ext + 0.05 * rho)
    okt = np.nonzero(worst < 0)[0]
    if not len(okt):
        return None
    d = np.zeros(3)
    d[ia] = d[ib] = dd
    d[it] = float(u[int(okt[0])] * dmax[it])
    return {"sides": tuple(sides), "d": d, "roles": (int(it), int(ia), int(ib)), "s": s_dir, "n": n_dir}


def _template_has_room(tp, chains) -> bool:
    """Whether each chain of a template keeps room for its tube with the offset at its
    other end as it stands."""
    for (ci, side), di in zip(tp["sides"], tp["d"]):
        ch = chains[ci]
        other = ch.d1 if side == 0 else ch.d0
        if ch.start == ch.end:  # a loop through this joint: both of its ends are here
            return False
        r = float(ch.curve.radius(0.5 * ch.curve.length))
        if di + other > ch.curve.length - 0.25 * r:
            return False
    return True


def _template_patch(V, chains, tp):
    """The template's five polygons (global vertex ids), oriented against the tube quads."""
    it, ia, ib = tp["roles"]
    s_dir, n_dir = tp["s"], tp["n"]
    lab, req = {}, []
    for role, i in (("t", it), ("a", ia), ("b", ib)):
        ci, side = tp["sides"][i]
        ring = chains[ci].ring[0] if side == 0 else chains[ci].ring[-1]
        c = V[ring].mean(axis=0)
        for v in ring:
            key = (role, "+" if (V[v] - c) @ s_dir > 0 else "-", "+" if (V[v] - c) @ n_dir > 0 else "-")
            if key in lab:
                return None
            lab[key] = int(v)
        for j in range(4):  # the direction in which the patch must use each ring edge
            a, b = int(ring[j]), int(ring[(j + 1) % 4])
            req.append((b, a) if side == 0 else (a, b))
    L = lambda *k: lab[k]  # noqa: E731
    polys = [
        [L("t", "+", "+"), L("t", "-", "+"), L("b", "-", "+"), L("b", "+", "+"), L("a", "-", "+"), L("a", "+", "+")],
        [L("t", "+", "+"), L("a", "+", "+"), L("a", "+", "-"), L("t", "+", "-")],
        [L("t", "+", "-"), L("a", "+", "-"), L("a", "-", "-"), L("b", "+", "-"), L("b", "-", "-"), L("t", "-", "-")],
        [L("t", "-", "+"), L("t", "-", "-"), L("b", "-", "-"), L("b", "-", "+")],
        [L("a", "-", "+"), L("b", "+", "+"), L("b", "+", "-"), L("a", "-", "-")],
    ]
    want = set(req)
    out = []
    for p in polys:
        e = set(zip(p, p[1:] + p[:1]))
        if e & want:
            out.append(p)
        elif {(b, a) for a, b in e} & want:
            out.append(p[::-1])
        else:
            return None
    # every edge of the patch used once each way (ring edges once, against the tubes)
    used = [e for p in out for e in zip(p, p[1:] + p[:1])]
    if len(set(used)) != len(used) or not want <= set(used):
        return None
    inner = set(used) - want
    if any((b, a) not in inner for a, b in inner):
        return None
    return [np.asarray(p, np.int64) for p in out]


def _apply_frame_constraints(chains, constraints) -> None:
    """Up-vectors that must hold at chain ends (mod the square's 90 degrees): RMF from one
    end; with both ends fixed, the residual twist is spread along the chain."""
    for ci, want in constraints.items():
        ch = chains[ci]
        if 0 in want:
            ups = rotation_minimizing_ups(ch.centers, ch.tangents, want[0])
        else:
            ups = rotation_minimizing_ups(ch.centers[::-1], ch.tangents[::-1], want[1])[::-1]
        if 0 in want and 1 in want:
            t1, u1 = ch.tangents[-1], ups[-1]
            w1 = np.cross(t1, u1)
            tgt = want[1] - (want[1] @ t1) * t1
            phi = float(np.arctan2(tgt @ w1, tgt @ u1))
            resid = phi - np.round(phi / (np.pi / 2)) * (np.pi / 2)
            x = np.asarray(ch.x, float)
            frac = (x - x[0]) / max(x[-1] - x[0], 1e-300)
            ang = resid * frac
            ups = ups * np.cos(ang)[:, None] + np.cross(ch.tangents, ups) * np.sin(ang)[:, None]
        ch.ups = ups


def _hull_patch(points: np.ndarray, squares: list[np.ndarray], scale: float):
    """Convex hull of the joint squares' corners minus the squares: planar polygons (global ids).

    ``points`` (p, 3) corner coordinates, ``squares`` lists of 4 local indices each.
    Returns a list of local-index polygons, CCW seen from outside, or None when a
    square is not a hull face.
    """
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points)
    tri = hull.simplices
    eq = hull.equations
    # orient triangles outward
    n = np.cross(points[tri[:, 1]] - points[tri[:, 0]], points[tri[:, 2]] - points[tri[:, 0]])
    flip = np.einsum("ij,ij->i", n, eq[:, :3]) < 0
    tri = tri.copy()
    tri[flip] = tri[flip][:, [0, 2, 1]]
    owner = np.full(len(points), -1)
    for si, sq in enumerate(squares):
        owner[sq] = si
    # group coplanar adjacent triangles (qhull's neighbours; connected components)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = len(tri)
    ta = np.repeat(np.arange(m), 3)
    tb = hull.neighbors.reshape(-1)
    same = (np.abs(eq[ta, :3] - eq[tb, :3]).max(axis=1) < 1e-6) & (np.abs(eq[ta, 3] - eq[tb, 3]) < 1e-6 * scale)
    adj = coo_matrix((np.ones(int(same.sum())), (ta[same], tb[same])), shape=(m, m))
    _, lab = connected_components(adj, directed=False)
    order = np.argsort(lab, kind="stable")
    cuts = np.nonzero(np.diff(lab[order]))[0] + 1
    groups = {i: list(g) for i, g in enumerate(np.split(order, cuts))}
    polys = []
    found = set()
    for g in groups.values():
        verts = np.unique(tri[g].ravel())
        own = owner[verts]
        if len(verts) == 4 and own[0] >= 0 and np.all(own == own[0]):
            found.add(int(own[0]))
            continue
        # a square's corners must never make another facet of 3+ of its own points only
        # boundary loop of the group, ordered CCW around the facet normal
        normal = eq[g[0], :3]
        c = points[verts].mean(axis=0)
        e1 = perpendicular(normal)
        e2 = np.cross(normal, e1)
        ang = np.arctan2((points[verts] - c) @ e2, (points[verts] - c) @ e1)
        polys.append(verts[np.argsort(ang)])
    if len(found) != len(squares):
        return None
    return polys


def select_trunk(in_dir, in_radius, candidates, *, lam: float = 0.5) -> int:
    """Eq. (3): index of the trunk continuation among ``candidates``.

    ``in_dir`` is the incoming branch's tangent at the joint (pointing into it),
    ``candidates`` a list of ``(out_dir, mean_radius)`` with out_dir pointing away
    (incoming ones already reversed). Omega = lam * theta + (1 - lam) * |r - r_in|.
    """
    best, best_i = np.inf, -1
    for i, (d, r) in enumerate(candidates):
        theta = float(np.arccos(np.clip(np.dot(in_dir, d), -1, 1)))
        om = lam * theta + (1 - lam) * abs(r - in_radius)
        if om < best:
            best, best_i = om, i
    return best_i


# --------------------------------------------------------------------------- main
class _WindowRetry(Exception):
    """A side window that cannot be built; the node is tiled as an ordinary joint."""

    def __init__(self, node, why: str):
        super().__init__(node, why)
        self.node, self.why = node, why


def tile_graph(graph: VascularGraph, *, params: TilingParams = TilingParams(),
               open_ends: bool = False) -> BaseMesh:
    """Build the L0 base mesh of ``graph`` (validated, mm). See the module docstring."""
    excluded: set = set()
    refused: dict = {}
    while True:
        windows = _find_windows(graph, params, frozenset(excluded))
        try:
            bm = _tile(graph, params, open_ends, windows)
        except _WindowRetry as e:
            excluded.add(e.node)
            refused[int(e.node)] = e.why
            continue
        bm.info["side_windows"] = len(windows)
        bm.info["side_windows_refused"] = refused
        return bm


def _window_geometry(graph, chains, windows, K):
    """Per window: side chain, trunk chain, the node's arc position on the trunk, the side's
    start offset (its first square clear of the trunk's tube) and the window half-length."""
    out = {}
    for n, w in windows.items():
        sb, se = w["side"]
        side = [ci for ci, ch in enumerate(chains) if ch.start == n and not ch.closed
                and ch.pieces[0].branch == sb and ch.pieces[0].forward == (se == 0)]
        if not side or any(ch.end == n and ch.pieces[-1].branch == sb for ch in chains):
            raise _WindowRetry(n, "side chain")
        cs = side[0]
        tb, te = w["trunk"][0]
        trunk = None
        for ci, ch in enumerate(chains):
            for pc in ch.pieces:
                if pc.branch == tb and ci != cs:
                    at_source = te == 0
                    trunk = (ci, (pc.s0 if pc.forward else pc.s1) if at_source else (pc.s1 if pc.forward else pc.s0))
        if trunk is None or chains[trunk[0]].closed:
            raise _WindowRetry(n, "trunk chain")
        ct, s_n = trunk
        tc, sc = chains[ct].curve, chains[cs].curve
        C, T, R = tc.position(s_n), tc.tangent(s_n), float(tc.radius(s_n))
        u = np.linspace(0.0, 0.8 * sc.length, 200)
        P, Ts, r = sc.position(u), sc.tangent(u), sc.radius(u)
        rel = P - C
        radial = rel - (rel @ T)[:, None] * T
        D = np.linalg.norm(radial, axis=1)
        e_r = radial / np.maximum(D, 1e-300)[:, None]
        rho = K * np.sqrt(2.0) * r
        extent = rho * np.sqrt(np.clip(1.0 - np.einsum("ij,ij->i", Ts, e_r) ** 2, 0.0, 1.0))
        clear = D - extent >= K * np.sqrt(2.0) * R + 0.25 * rho
        if not clear.any():
            raise _WindowRetry(n, "side never clears the trunk")
        i0 = int(np.argmax(clear))
        half = 1.1 * float(rho[i0])
        out[n] = {"side": cs, "trunk": ct, "s": float(s_n), "d0": float(u[i0]), "half": half}
    # windows on one vessel must not overlap
    by_trunk: dict = {}
    for n, g in out.items():
        by_trunk.setdefault(g["trunk"], []).append((g["s"], n))
    for ct, lst in by_trunk.items():
        lst.sort()
        for (s1, n1), (s2, n2) in zip(lst[:-1], lst[1:]):
            f = (s2 - s1) / (1.25 * (out[n1]["half"] + out[n2]["half"]))
            if f < 0.55:
                raise _WindowRetry(n2, "overlapping windows")
            if f < 1.0:  # narrower windows (the side's funnel then tapers a little less)
                out[n1]["half"] *= f
                out[n2]["half"] *= f
    return out


def _tile(graph: VascularGraph, params: TilingParams, open_ends: bool, windows: dict) -> BaseMesh:
    K = square_scale(params.design_level)
    chains, passthrough = _build_chains(graph, params, windows)
    for ch in chains:
        ch.curve = _chain_curve(graph, ch, params)
        if ch.closed:
            _closed_curve_fix(ch.curve)
    win = _window_geometry(graph, chains, windows, K)
    win_side = {g["side"]: n for n, g in win.items()}
    for g in win.values():
        chains[g["side"]].d0 = g["d0"]
    inc = graph.incidence()
    joint_nodes = [n for n, e in inc.items() if len(e) >= 2 and n not in passthrough]
    # chain sides at each joint node
    sides_at: dict[int, list[tuple[int, int]]] = {n: [] for n in joint_nodes}
    for ci, ch in enumerate(chains):
        if ch.closed:
            continue
        if ch.start in sides_at:
            sides_at[ch.start].append((ci, 0))
        if ch.end in sides_at:
            sides_at[ch.end].append((ci, 1))
    # clusters of joints (union-find); merged when a chain between them is too short
    cparent = {n: n for n in joint_nodes}

    def cfind(a):
        while cparent[a] != a:
            cparent[a] = cparent[cparent[a]]
            a = cparent[a]
        return a

    contracted: set[int] = set()
    swallowed: set[int] = set()
    info = {"joints": len(joint_nodes), "clusters_merged": 0}

    # the clusters change only where a chain is contracted or swallowed: rebuilding them from
    # every joint at each query made the joint rounds quadratic (a 5 180-branch tree: 9 253
    # rebuilds, half of its 98 s), so they are cached until the next change
    cache = {"version": 0, "at": -1, "clusters": None}

    def current_clusters():
        if cache["at"] != cache["version"]:
            cl: dict[int, list[tuple[int, int]]] = {}
            for n in joint_nodes:
                cl.setdefault(cfind(n), []).extend(s for s in sides_at[n] if s[0] not in contracted)
            cache["clusters"], cache["at"] = cl, cache["version"]
        return cache["clusters"]

    def contract(ci):
        ch = chains[ci]
        ra, rb = cfind(ch.start), cfind(ch.end)
        if ra == rb:
            return False
        cparent[ra] = rb
        contracted.add(ci)
        cache["version"] += 1
        info["clusters_merged"] += 1
        return True

    solved: dict = {}
    templ: dict = {}  # cluster id -> bifurcation template (see _solve_template)
    for _round in range(len(chains) + 1):
        clusters = current_clusters()
        bad = []
        for cid, sides in clusters.items():
            key = tuple(sides)
            if key not in solved:
                d, ok = _solve_offsets(sides, chains, K, params)
                tp = None
                if len(sides) == 3 and params.bifurcation_template:
                    tp = _solve_template(sides, chains, K)
                    if ok and tp is not None:
                        # the template's saddle where it needs less room than the hull's web
                        r = np.array([float(_side_geom(chains[ci], sd, 0.0)[2]) for ci, sd in sides])
                        if (tp["d"] / r).max() > (d / r).max():
                            tp = None
                solved[key] = (d, ok, tp)
            d, ok, tp = solved[key]
            templ.pop(cid, None)
            if tp is not None and _template_has_room(tp, chains):
                d, ok = tp["d"], True
                templ[cid] = tp
            for (ci, side), di in zip(sides, d):
                if side == 0:
                    chains[ci].d0 = di
                else:
                    chains[ci].d1 = di
            if not ok:
                bad.append(cid)
        changed = False

        def short(ch):  # a chain that is no more than its joints' own size
            ra = K * np.sqrt(2.0) * float(ch.curve.radius(0.0))
            rb = K * np.sqrt(2.0) * float(ch.curve.radius(ch.curve.length))
            return ch.curve.length < 2.0 * (ra + rb)

        # chains whose two joint offsets leave no room for a tube: merge short ones
        for ci, ch in enumerate(chains):
            if ci in contracted or ch.closed or ch.start not in cparent or ch.end not in cparent:
                continue
            r = float(ch.curve.radius(0.5 * ch.curve.length))
            if ch.d0 + ch.d1 > ch.curve.length - 0.1 * r and short(ch):
                changed |= contract(ci)
        for cid in bad:
            if cid not in current_clusters():
                continue
            # leaf branches that cannot get out of the other vessels at the joint and whose
            # centerline lies inside them add nothing to the surface: they are left out
            # (reported). A leaf that only crowds the others (two daughters a few degrees
            # apart, a wide trunk beside a thin fold-back) is kept: the funnel patches it.
            # Thinnest first, so of two leaves inside each other the wider one stays.
            here = current_clusters()[cid]
            for ci, side in sorted(here, key=lambda s: float(np.mean(chains[s[0]].curve.radius(
                    np.linspace(0.0, chains[s[0]].curve.length, 9))))):
                ch = chains[ci]
                far = ch.end if side == 0 else ch.start
                d_side = ch.d0 if side == 0 else ch.d1
                if far not in cparent and not ch.closed and d_side >= 0.95 * ch.curve.length - 1e-9:
                    others = [chains[cj] for cj, _ in here if cj != ci and cj not in swallowed]
                    if others and _lies_inside(ch, others):
                        contracted.add(ci)
                        cache["version"] += 1
                        swallowed.add(ci)
                        changed = True
            if cid not in current_clusters():
                continue
            cand = sorted((chains[ci].curve.length, ci) for ci, _ in current_clusters()[cid]
                          if chains[ci].start in cparent and chains[ci].end in cparent
                          and cfind(chains[ci].start) != cfind(chains[ci].end) and short(chains[ci]))
            if cand:
                changed |= contract(cand[0][1])
        if not changed:
            break
    # joints whose branch ends cannot be separated (near-parallel or overlapping branches,
    # loops shorter than their joints): offsets are clamped to leave room for every tube and
    # the joint is patched by the funnel construction of _funnel_patch
    fallback = {cid for cid in bad if cid in current_clusters()}
    live = current_clusters()
    templ = {cid: tp for cid, tp in templ.items() if cid in live and tuple(live[cid]) == tp["sides"]}

    def clamp_offsets():
        for ci, ch in enumerate(chains):
            if ci in contracted or ch.closed or (ch.start not in cparent and ch.end not in cparent):
                continue
            r = float(ch.curve.radius(0.5 * ch.curve.length))
            room = ch.curve.length - 0.2 * r
            if ch.d0 + ch.d1 > room:
                f = max(room, 0.1 * ch.curve.length) / (ch.d0 + ch.d1)
                ch.d0, ch.d1 = ch.d0 * f, ch.d1 * f
                fallback.update(cfind(n) for n in (ch.start, ch.end) if n in cparent)

    clamp_offsets()
    # a template joint pushed to the funnel by a clamped neighbour takes the hull's offsets:
    # the template may put the trunk's square on the joint node itself (offset 0), where the
    # funnel's sphere around the node has no room (zero-area joint faces)
    while redo := [cid for cid in templ if cid in fallback]:
        for cid in redo:
            for (ci, side), di in zip(live[cid], solved[tuple(live[cid])][0]):
                if side == 0:
                    chains[ci].d0 = di
                else:
                    chains[ci].d1 = di
            del templ[cid]
        clamp_offsets()
    # a funnel needs no separation: the separation solve's offsets there (up to 95 % of a chain,
    # tens of millimetres where a tracer drew two daughters along one segment or a branch back
    # along its parent) would be a convex web that long; a few radii are enough room
    if params.funnel_max_offset_radii > 0:
        for cid in fallback:
            for ci, side in live.get(cid, []):
                ch = chains[ci]
                if ci in contracted:
                    continue
                at = 0.0 if side == 0 else ch.curve.length
                cap = params.funnel_max_offset_radii * K * np.sqrt(2.0) * float(ch.curve.radius(at))
                if side == 0:
                    ch.d0 = min(ch.d0, cap)
                else:
                    ch.d1 = min(ch.d1, cap)
    info["funnel_joints"] = len(fallback)
    info["swallowed_branches"] = sorted(int(p.branch) for ci in swallowed for p in chains[ci].pieces)
    for n, g in win.items():
        if g["trunk"] in contracted or g["side"] in contracted:
            raise _WindowRetry(n, "chain merged into a joint")
    # ----------------------------------------------------------------- sections
    sp = params.sections
    conv = []
    for ci, ch in enumerate(chains):
        if ci in contracted:
            continue
        L = ch.curve.length
        if ch.closed:
            x, inf = _distribute(ch, 0.0, L, sp)
            x = x[:-1]  # periodic: last == first
        else:
            a, b = ch.d0, L - ch.d1
            if b - a < 1e-6 * L:  # relative to the chain (was an absolute 1e-6 mm below 1 mm)
                raise MeshError(
                    f"branch {ch.pieces[0].branch}: too short ({L:.3g} mm) for the joints at its ends; "
                    "merge it into the joint or lengthen it")
            x, inf = _distribute(ch, a, b, sp)
        conv.append(inf["converged"])
        x = _drop_overlapping(ch.curve, x, K, closed=ch.closed)
        for n, g in win.items():
            if g["trunk"] != ci:
                continue
            h = g["half"]
            lo, hi = g["s"] - h, g["s"] + h
            if lo < x[0] + 0.3 * h or hi > x[-1] - 0.3 * h:
                raise _WindowRetry(n, "no room on the trunk")
            keep = np.abs(x - g["s"]) > 1.6 * h
            x = np.unique(np.concatenate([x[keep], [x[0], x[-1], lo, hi]]))
            g["lo"] = lo
        if ci in win_side and x[0] >= x[-1]:
            raise _WindowRetry(win_side[ci], "side too short")
        ch.x = x
        ch.centers = ch.curve.position(x)
        ch.radii = ch.curve.radius(x)
        t = ch.curve.tangent(x)
        ch.tangents = t
        if params.fit_to_lumen and len(x) > 2:
            fixed = np.zeros(len(x), bool)
            if not ch.closed:
                fixed[0] = fixed[-1] = True
            for g in win.values():
                if g["trunk"] == ci:
                    fixed |= np.abs(x - g["s"]) <= 2.0 * g["half"]
            ch.centers, ch.radii = _fit_sections_to_lumen(graph, ch, ch.centers, ch.radii, t, fixed,
                                                          params.fit_max_shift_radii)
        if params.interpolate_centers:
            ch.centers = _interpolating_controls(ch.centers, closed=ch.closed, radii=ch.radii)
    info["broyden_converged"] = int(sum(conv))
    info["broyden_runs"] = len(conv)
    # ----------------------------------------------------------------- frames (TileTree order)
    _propagate_frames(graph, chains, contracted, cfind, cparent, params, info)
    constraints: dict = {}
    for n, g in win.items():
        # the side's squares start with edges along and across the through-going vessel
        side = chains[g["side"]]
        t_trunk = chains[g["trunk"]].curve.tangent(g["s"])
        t0 = side.tangents[0]
        up0 = t_trunk - (t_trunk @ t0) * t0
        if np.linalg.norm(up0) < 1e-9:
            raise _WindowRetry(n, "side along trunk")
        constraints.setdefault(g["side"], {})[0] = up0 / np.linalg.norm(up0)
    templ = {cid: tp for cid, tp in templ.items() if cid not in fallback}
    for tp in templ.values():
        # every square at a template joint with edges along the bifurcation plane
        for ci, side in tp["sides"]:
            t = chains[ci].tangents[0] if side == 0 else chains[ci].tangents[-1]
            u = tp["n"] - (tp["n"] @ t) * t
            if np.linalg.norm(u) > 1e-9:
                constraints.setdefault(ci, {})[side] = u / np.linalg.norm(u)
    _apply_frame_constraints(chains, constraints)
    info["bifurcation_templates"] = len(templ)
    if not open_ends and params.round_caps:
        for ci, ch in enumerate(chains):
            if ci in contracted or ch.closed:
                continue
            _add_round_caps(ch, ch.start not in cparent and ci not in win_side, ch.end not in cparent,
                            params.cap_rings)
    # ----------------------------------------------------------------- vertices and faces
    verts: list[np.ndarray] = []
    quad_blocks: list[np.ndarray] = []
    quad_branch: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    fb: list[int] = []
    fn: list[int] = []
    nv = 0
    ang = np.radians(45.0 + 90.0 * np.arange(4))
    for ci, ch in enumerate(chains):
        if ci in contracted:
            continue
        w = np.cross(ch.tangents, ch.ups)
        a = K * np.sqrt(2.0) * ch.radii  # corner distance of a square of half-side K r
        corners = (ch.centers[:, None, :] + a[:, None, None] * (
            np.cos(ang)[None, :, None] * ch.ups[:, None, :] + np.sin(ang)[None, :, None] * w[:, None, :]))
        m = len(ch.x)
        ch.ring = nv + np.arange(4 * m).reshape(m, 4)
        verts.append(corners.reshape(-1, 3))
        nv += 4 * m
        # tube quads (TileTrivially), vectorised: ring i corner j -> ring i+1
        bids = np.asarray(_piece_branch_at(ch, 0.5 * (ch.x[:-1] + ch.x[1:])), dtype=np.int64)
        r0, r1 = ch.ring[:-1], ch.ring[1:]
        rn0, rn1 = np.roll(r0, -1, axis=1), np.roll(r1, -1, axis=1)
        blk = np.stack([r0, rn0, rn1, r1], axis=2).reshape(-1, 4)
        bq = np.repeat(bids, 4)
        keep = np.ones(len(blk), bool)
        for n, g in win.items():
            if g["trunk"] != ci:
                continue
            # the tube quad between the window's two rings that faces the side branch
            i = int(np.argmin(np.abs(ch.x - g["lo"])))
            side_c = chains[g["side"]].curve.position(g["d0"])
            t = ch.curve.tangent(g["s"])
            e = side_c - ch.curve.position(g["s"])
            e = e - (e @ t) * t
            mid = corners[i] + np.roll(corners[i], -1, axis=0) + corners[i + 1] + np.roll(corners[i + 1], -1, axis=0)
            j = int(np.argmax((0.25 * mid - 0.5 * (ch.centers[i] + ch.centers[i + 1])) @ e))
            keep[4 * i + j] = False
            g["window"] = blk[4 * i + j].copy()
        quad_blocks.append(blk[keep])
        quad_branch.append(bq[keep])
        if ch.closed:
            r0, r1 = ch.ring[-1], np.roll(ch.ring[0], -ch.shift)
            bl = _piece_branch_at(ch, np.array([0.5 * (ch.x[-1] + ch.curve.length)]))[0]
            for j in range(4):
                jn = (j + 1) % 4
                faces.append(np.array([r0[j], r0[jn], r1[jn], r1[j]]))
                fb.append(bl)
                fn.append(-1)
            continue
        # caps at graph ends
        for side, node in ((0, ch.start), (1, ch.end)):
            if node in cparent or (side == 0 and ci in win_side):
                continue
            if open_ends:
                continue
            ring = ch.ring[0][::-1] if side == 0 else ch.ring[-1]
            faces.append(np.array(ring))
            fb.append(ch.pieces[0].branch if side == 0 else ch.pieces[-1].branch)
            fn.append(node)
    V = np.concatenate(verts) if verts else np.zeros((0, 3))
    # side windows: the window quad's loop (outward, like the tube quad it replaces) joined to
    # the side's first square by four quads, corners matched by the least-distance rotation
    # A small branch first gets an inset quad in the window's plane, about the size of its own
    # square, so that its ostium is not as wide as the whole quadrant of the wider vessel.
    extra = []
    for n, g in win.items():
        side = chains[g["side"]]
        W, S = g["window"], side.ring[0]
        sb = side.pieces[0].branch
        Wc = V[W].mean(axis=0)
        a = np.linalg.norm(V[W] - Wc, axis=1)
        f = float(np.clip(params.window_inset * K * np.sqrt(2.0) * side.radii[0] / max(a.min(), 1e-300), 0.3, 1.0))
        if f < 0.9:
            I = len(V) + sum(len(e) for e in extra) + np.arange(4)
            extra.append(Wc + f * (V[W] - Wc))
            for j in range(4):
                jn = (j + 1) % 4
                faces.append(np.array([W[j], W[jn], I[jn], I[j]]))
                fb.append(sb)
                fn.append(n)
            W = I
        g["loop"] = W
    if extra:
        V = np.vstack([V] + extra)
    for n, g in win.items():
        W, S = g["loop"], chains[g["side"]].ring[0]
        k = int(np.argmin([np.sum((V[np.roll(W, -k)] - V[S]) ** 2) for k in range(4)]))
        Wk = np.roll(W, -k)
        for j in range(4):
            jn = (j + 1) % 4
            faces.append(np.array([Wk[j], Wk[jn], S[jn], S[j]]))
            fb.append(chains[g["side"]].pieces[0].branch)
            fn.append(n)
    # joint patches
    clusters: dict[int, list[tuple[int, int]]] = {}
    for n in joint_nodes:
        clusters.setdefault(cfind(n), []).extend(s for s in sides_at[n] if s[0] not in contracted)
    scale = float(np.ptp(V, axis=0).max()) if len(V) else 1.0

    def clusters_nodes(cid):
        return [graph.nodes[n] for n in joint_nodes if cfind(n) == cid]

    for cid, sides in clusters.items():
        if not sides:
            continue
        if len(sides) == 1:  # every other branch there was swallowed: close like an end
            ci, side = sides[0]
            ring = chains[ci].ring[0][::-1] if side == 0 else chains[ci].ring[-1]
            faces.append(np.array(ring))
            fb.append(-1)
            fn.append(cid)
            continue
        ids = []
        squares = []
        for (ci, side) in sides:
            ring = chains[ci].ring[0] if side == 0 else chains[ci].ring[-1]
            squares.append(np.arange(len(ids), len(ids) + 4))
            ids.extend(ring.tolist())
        ids = np.asarray(ids)
        if cid in templ:
            tpolys = _template_patch(V, chains, templ[cid])
            if tpolys is not None:
                for p in tpolys:
                    faces.append(p)
                    fb.append(-1)
                    fn.append(cid)
                continue
            info["bifurcation_templates"] -= 1
        polys = None if cid in fallback else _hull_patch(V[ids], squares, scale)
        if polys is None:
            info["funnel_joints"] += cid not in fallback
            V, polys, ids = _funnel_patch(V, chains, sides, [g for g in clusters_nodes(cid)], scale)
            if polys is None:
                raise MeshError(f"joint at node {cid} ({len(sides)} branches) could not be patched")
        for p in polys:
            faces.append(ids[p])
            fb.append(-1)
            fn.append(cid)
    boundary = 0
    if open_ends:
        boundary = sum(1 for ci, ch in enumerate(chains) if ci not in contracted and not ch.closed
                       for node in (ch.start, ch.end) if node not in cparent)
    sections = _branch_sections(graph, chains, contracted)
    info["chains"] = len(chains) - len(contracted)
    info["square_half_side_radii"] = K
    quads = np.concatenate(quad_blocks) if quad_blocks else np.zeros((0, 4), np.int64)
    qb = np.concatenate(quad_branch) if quad_branch else np.zeros(0, np.int64)
    return BaseMesh(V, quads, qb, faces, np.asarray(fb, dtype=np.int64), np.asarray(fn, dtype=np.int64),
                    sections, boundary, info)


def _funnel_patch(V, chains, sides, node_positions, scale):
    """Joint patch that needs no separation of the branch ends.

    Every branch end ring at the joint gets a small square on a sphere around the
    joint centre, in the direction of the ring, small enough that all of them are
    faces of their convex hull (any two distinct directions allow it); each ring is
    joined to its small square by four quads (a funnel), and the hull of the small
    squares minus the squares closes the joint. Used where branches at a joint are
    near-parallel or overlap, so the squares of the branches themselves cannot be
    separated. Returns ``(V, polys, ids)`` with V extended by the small squares.
    """
    centre = np.mean(np.asarray(node_positions), axis=0)
    k = len(sides)
    rings, cen, outs = [], [], []
    for ci, side in sides:
        ch = chains[ci]
        ring = ch.ring[0] if side == 0 else ch.ring[-1]
        rings.append(ring)
        cen.append(V[ring].mean(axis=0))
        outs.append(ch.tangents[0] if side == 0 else -ch.tangents[-1])
    cen, outs = np.asarray(cen), np.asarray(outs)
    dirs = cen - centre
    dist = np.linalg.norm(dirs, axis=1)
    dirs = np.where(dist[:, None] > 1e-9 * scale, dirs / np.maximum(dist, 1e-300)[:, None], outs)
    # separate coincident directions deterministically
    for i in range(k):
        for j in range(i):
            if dirs[i] @ dirs[j] > 1 - 1e-6:
                dirs[i] = dirs[i] + 1e-2 * perpendicular(dirs[i]) * (1 + i)
                dirs[i] /= np.linalg.norm(dirs[i])
    D = 0.5 * max(float(dist.min()), 1e-6 * scale)
    cos = np.clip(dirs @ dirs.T, -1, 1)
    np.fill_diagonal(cos, -1.0)
    theta = np.arccos(cos.max(axis=1))
    new_v, squares = [], []
    base = len(V)
    for i, (ci, side) in enumerate(sides):
        ring = rings[i]
        rho = min(0.45 * D * np.tan(theta[i] / 2.0), 0.5 * float(np.linalg.norm(V[ring[0]] - cen[i])))
        c = centre + D * dirs[i]
        a0 = V[ring[0]] - cen[i]
        a0 = a0 - (a0 @ dirs[i]) * dirs[i]
        if np.linalg.norm(a0) < 1e-12:
            a0 = perpendicular(dirs[i])
        a0 /= np.linalg.norm(a0)
        # same handedness about the outward direction as the ring it meets
        ring_n = np.cross(V[ring[1]] - V[ring[0]], V[ring[2]] - V[ring[1]])
        sgn = 1.0 if ring_n @ outs[i] >= 0 else -1.0
        b0 = sgn * np.cross(dirs[i], a0)
        ang = np.radians(90.0 * np.arange(4))
        sq = c + rho * (np.cos(ang)[:, None] * a0 + np.sin(ang)[:, None] * b0)
        squares.append(np.arange(4 * i, 4 * i + 4))
        new_v.append(sq)
    P = np.concatenate(new_v)
    polys = _hull_patch(P, squares, scale)
    if polys is None:
        return V, None, None
    out = [np.asarray(p) for p in polys]
    # funnels: ring -> small square, oriented as the tube quads next to them
    for i, (ci, side) in enumerate(sides):
        r = rings[i]
        t = np.arange(4 * i, 4 * i + 4)
        for j in range(4):
            jn = (j + 1) % 4
            if side == 0:
                out.append(np.array([-1 - t[j], -1 - t[jn], r[jn], r[j]]))
            else:
                out.append(np.array([r[j], r[jn], -1 - t[jn], -1 - t[j]]))
    # global ids: hull polygons index P (local), funnel entries use -1-local for P and >=0 for V
    V2 = np.concatenate([V, P])
    res = []
    for p in out[:len(polys)]:
        res.append(base + p)
    for p in out[len(polys):]:
        res.append(np.where(p < 0, base + (-1 - p), p))
    ids = np.arange(len(V2))
    return V2, res, ids


def _add_round_caps(ch: _Chain, at_start: bool, at_end: bool, rings) -> None:
    """Extra rings past a graph end, (offset, size) in radii, so the subdivided end is a dome
    reaching about one radius past the end node (like the round end of a capsule)."""
    for flag, side in ((at_start, 0), (at_end, 1)):
        if not flag:
            continue
        i = 0 if side == 0 else -1
        sgn = -1.0 if side == 0 else 1.0
        c, t, u, r, x = ch.centers[i], ch.tangents[i], ch.ups[i], ch.radii[i], ch.x[i]
        add_c = np.array([c + sgn * t * e * r for e, _ in rings])
        add_r = np.array([f * r for _, f in rings])
        add_x = np.array([x + sgn * e * r for e, _ in rings])
        n = len(rings)
        if side == 0:
            ch.centers = np.vstack([add_c[::-1], ch.centers])
            ch.radii = np.concatenate([add_r[::-1], ch.radii])
            ch.x = np.concatenate([add_x[::-1], ch.x])
            ch.tangents = np.vstack([np.tile(t, (n, 1)), ch.tangents])
            ch.ups = np.vstack([np.tile(u, (n, 1)), ch.ups])
        else:
            ch.centers = np.vstack([ch.centers, add_c])
            ch.radii = np.concatenate([ch.radii, add_r])
            ch.x = np.concatenate([ch.x, add_x])
            ch.tangents = np.vstack([ch.tangents, np.tile(t, (n, 1))])
            ch.ups = np.vstack([ch.ups, np.tile(u, (n, 1))])


def _chain_cones(graph: VascularGraph, ch: _Chain):
    """The round cones between consecutive raw samples of a chain's branches."""
    from .lumen import RoundCones

    p0, p1, r0, r1 = [], [], [], []
    for pc in ch.pieces:
        b = graph.branches[pc.branch]
        p0.append(b.points[:-1])
        p1.append(b.points[1:])
        r0.append(b.radii[:-1])
        r1.append(b.radii[1:])
    e = np.zeros((0, 3))
    return RoundCones(np.concatenate(p0), np.concatenate(p1), np.concatenate(r0), np.concatenate(r1), e, e)


def _fit_sections_to_lumen(graph, ch, centers, radii, tangents, fixed, max_shift, n_rays: int = 8,
                           iters: int = 24, max_out: float = 2.0, ray_cap: float = 4.0):
    """Centres and radii of a chain's cross-sections refitted, in their planes, to the union of
    round cones of the chain's own raw samples (see ``TilingParams.fit_to_lumen``).

    Along ``n_rays`` rays in each section's plane the boundary is found by sphere tracing from
    the centre (the union's signed distance never exceeds the depth, so no step crosses the
    boundary; a ray is stopped at 2.5 radii); the algebraic least-squares circle through the
    hits (exact for a circle) gives the new centre and radius, the shift capped at
    ``max_shift`` radii and the radius ratio at 1.5 either way. A section whose centre lies
    outside the union, ``fixed`` ones (joints, windows, chain ends) and ones whose fit is
    degenerate are left as they are.
    """
    from .lumen import lumen_sdf
    from .sections import perpendicular

    cones = _chain_cones(graph, ch)
    c = np.asarray(centers, float)
    r = np.asarray(radii, float)
    t = np.asarray(tangents, float)
    free = np.nonzero(~fixed)[0]
    if not len(free):
        return c, r
    inside = lumen_sdf(c[free], cones) < 0
    free = free[inside]
    if not len(free):
        return c, r
    e1 = np.array([perpendicular(v) for v in t[free]])
    e2 = np.cross(t[free], e1)
    th = 2 * np.pi * np.arange(n_rays) / n_rays
    d = np.cos(th)[None, :, None] * e1[:, None, :] + np.sin(th)[None, :, None] * e2[:, None, :]  # (m, k, 3)
    m = len(free)
    dist = np.zeros((m, n_rays))
    cap = ray_cap * r[free][:, None] * np.ones((1, n_rays))
    active = np.ones((m, n_rays), bool)
    tol = 1e-3 * r[free][:, None]
    for _ in range(iters):
        ii, kk = np.nonzero(active)
        if not len(ii):
            break
        q = c[free][ii] + dist[ii, kk][:, None] * d[ii, kk]
        f = lumen_sdf(q, cones, k=8)
        step = np.maximum(-f, 0.0)
        dist[ii, kk] = np.minimum(dist[ii, kk] + np.maximum(step, 0.0), cap[ii, kk])
        done = (step <= tol[ii, 0]) | (dist[ii, kk] >= cap[ii, kk])
        active[ii[done], kk[done]] = False
    # hits in plane coordinates; Kasa fit x^2 + y^2 + a x + b y + g = 0
    hx, hy = dist * np.cos(th)[None, :], dist * np.sin(th)[None, :]
    A = np.stack([hx, hy, np.ones_like(hx)], axis=2)                     # (m, k, 3)
    rhs = -(hx ** 2 + hy ** 2)
    AtA = np.einsum("mki,mkj->mij", A, A)
    Atb = np.einsum("mki,mk->mi", A, rhs)
    ok = np.abs(np.linalg.det(AtA)) > 1e-12 * np.maximum(r[free], 1e-9) ** 4
    sol = np.zeros((m, 3))
    sol[ok] = np.linalg.solve(AtA[ok], Atb[ok][..., None])[..., 0]
    cx, cy = -0.5 * sol[:, 0], -0.5 * sol[:, 1]
    rr = np.sqrt(np.maximum(cx ** 2 + cy ** 2 - sol[:, 2], 0.0))
    r0 = r[free]
    ok &= np.isfinite(rr) & (rr > 0) & ~np.any(dist >= cap, axis=1)
    rr = np.clip(rr, r0 / 1.5, r0 * 1.5)
    delta = cx[:, None] * e1 + cy[:, None] * e2
    # toward the centre of curvature a shift brings the section planes' crossing line into the
    # tube (a fold): at most max_shift radii and never closer than 1.1 new radii to that line;
    # away from it (a corner cut by the smoothing) up to max_out radii
    kv = ch.curve.tangent(ch.x[free] + r0) - ch.curve.tangent(ch.x[free] - r0) if ch.x is not None else None
    if kv is not None and len(kv) == m:
        kv = kv / (2.0 * r0[:, None])
        kn = np.linalg.norm(kv, axis=1)
        nrm = kv / np.maximum(kn, 1e-300)[:, None]
        bend = np.where(kn > 1e-12, 1.0 / np.maximum(kn, 1e-300), np.inf)
        inward = np.einsum("ij,ij->i", delta, nrm)
        lim_in = np.clip(bend - 1.1 * rr, 0.0, max_shift * r0)
        over = np.maximum(inward - lim_in, 0.0)
        delta = delta - over[:, None] * nrm
    n_d = np.linalg.norm(delta, axis=1)
    f = np.where(n_d > max_out * r0, max_out * r0 / np.maximum(n_d, 1e-300), 1.0)
    delta = delta * f[:, None]
    c, r = c.copy(), r.copy()
    sel = free[ok]
    c[sel] = c[sel] + delta[ok]
    r[sel] = rr[ok]
    return c, r


def _interpolating_controls(c: np.ndarray, *, closed: bool, radii=None, max_shift_radii: float = 0.3) -> np.ndarray:
    """Control points whose cubic B-spline (the Catmull-Clark limit along a tube) passes
    through the points ``c`` (m, 3): solve (p[i-1] + 4 p[i] + p[i+1]) / 6 = c[i].

    Open chains keep their first and last points (they meet joints and caps). With
    ``radii``, no control moves more than ``max_shift_radii`` radii from its point: at
    kinks with unevenly spaced sections the exact solution oscillates from section to
    section and folds the tube.
    """
    out = _interpolating_solve(c, closed=closed)
    if radii is not None:
        d = out - c
        n = np.linalg.norm(d, axis=1)
        lim = max_shift_radii * np.asarray(radii, float)
        f = np.where(n > lim, lim / np.maximum(n, 1e-300), 1.0)
        out = c + d * f[:, None]
    return out


def _interpolating_solve(c: np.ndarray, *, closed: bool) -> np.ndarray:
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    m = len(c)
    if closed:
        if m < 3:
            return c
        i = np.arange(m)
        A = sp.coo_matrix((np.concatenate([np.full(m, 4 / 6), np.full(2 * m, 1 / 6)]),
                           (np.concatenate([i, i, i]), np.concatenate([i, (i - 1) % m, (i + 1) % m]))),
                          shape=(m, m)).tocsc()
        return np.asarray(spsolve(A, c)).reshape(m, 3)
    if m < 3:
        return c
    n = m - 2
    i = np.arange(n)
    rows = np.concatenate([i, i[1:], i[:-1]])
    cols = np.concatenate([i, i[1:] - 1, i[:-1] + 1])
    vals = np.concatenate([np.full(n, 4 / 6), np.full(n - 1, 1 / 6), np.full(n - 1, 1 / 6)])
    A = sp.coo_matrix((vals, (rows, cols)), shape=(n, n)).tocsc()
    rhs = c[1:-1].copy()
    rhs[0] -= c[0] / 6
    rhs[-1] -= c[-1] / 6
    out = c.copy()
    out[1:-1] = np.asarray(spsolve(A, rhs)).reshape(n, 3)
    return out


def _drop_overlapping(curve: Curve, x: np.ndarray, K: float, *, closed: bool) -> np.ndarray:
    """Leave out cross-sections whose square would cut the previous one (tight bends, kinks).

    Consecutive squares must each lie strictly in front of the other's plane; where a
    bend is tighter than the vessel's own radius this fails and the section is dropped
    (the first and last sections of an open chain are kept).
    """
    if len(x) < 3:
        return x
    c = curve.position(x)
    t = curve.tangent(x)
    rho = K * np.sqrt(2.0) * curve.radius(x)
    keep = [0]
    n = len(x)
    for i in range(1, n):
        k = keep[-1]
        d = c[i] - c[k]
        sin = np.sqrt(max(0.0, 1.0 - float(t[i] @ t[k]) ** 2))
        ok = (d @ t[k] - rho[i] * sin > 0.02 * rho[i]) and (d @ t[i] - rho[k] * sin > 0.02 * rho[k])
        if ok or (i == n - 1 and not closed and len(keep) == 1):
            keep.append(i)
        elif i == n - 1 and not closed:
            keep[-1] = i  # keep the chain's last section, drop the previous one instead
    return x[np.asarray(keep)]


def _piece_branch_at(ch: _Chain, x: np.ndarray) -> list[int]:
    s1 = np.array([p.s1 for p in ch.pieces])
    idx = np.searchsorted(s1, x, side="left")
    idx = np.clip(idx, 0, len(ch.pieces) - 1)
    return [ch.pieces[i].branch for i in idx]


def _propagate_frames(graph, chains, contracted, cfind, cparent, params, info):
    """Up-vectors for every chain: BFS from the graph's roots, eq. (2) at joints, RMF along chains."""
    # chain sides per "place" (cluster id or end node)
    def place(node):
        return ("j", cfind(node)) if node in cparent else ("e", node)

    at: dict = {}
    for ci, ch in enumerate(chains):
        if ci in contracted or ch.closed:
            continue
        at.setdefault(place(ch.start), []).append((ci, 0))
        at.setdefault(place(ch.end), []).append((ci, 1))
    done: set[int] = set()
    # end frames: (up, tangent into the place)
    frames_at: dict = {}
    mean_r = {ci: float(np.mean(ch.radii)) for ci, ch in enumerate(chains) if ch.radii is not None}
    roots = graph.roots()
    order = sorted(at, key=lambda p: (0 if p[0] == "e" and p[1] in roots else 1,
                                      -max(mean_r[c] for c, _ in at[p])))
    trunks = {}
    for start_place in order:
        queue = [start_place]
        while queue:
            pl = queue.pop(0)
            todo = [(ci, side) for ci, side in at[pl] if ci not in done]
            if not todo:
                continue
            parents = frames_at.get(pl, [])
            # trunk first (eq. 3) relative to the first chain that reached this place
            if parents and len(todo) > 1:
                up_in, n_in, r_in = parents[0]
                cand = []
                for ci, side in todo:
                    t = chains[ci].tangents[0] if side == 0 else -chains[ci].tangents[-1]
                    cand.append((t, mean_r[ci]))
                k = select_trunk(n_in, r_in, cand, lam=params.trunk_lambda)
                trunks[str(pl[1])] = int(chains[todo[k][0]].pieces[0 if todo[k][1] == 0 else -1].branch)
                todo = [todo[k]] + todo[:k] + todo[k + 1:]
            for ci, side in todo:
                if ci in done:
                    continue
                ch = chains[ci]
                t_out = ch.tangents[0] if side == 0 else -ch.tangents[-1]
                plist = [(u, n) for u, n, _ in frames_at.get(pl, [])]
                up0 = propagate_up(plist, t_out) if plist else perpendicular(t_out)
                if side == 0:
                    ups = rotation_minimizing_ups(ch.centers, ch.tangents, up0)
                else:
                    ups = rotation_minimizing_ups(ch.centers[::-1], ch.tangents[::-1], up0)[::-1]
                ch.ups = ups
                done.add(ci)
                # register both ends' frames
                for s2, p2 in ((0, place(ch.start)), (1, place(ch.end))):
                    u = ups[0] if s2 == 0 else ups[-1]
                    n_into = -ch.tangents[0] if s2 == 0 else ch.tangents[-1]
                    frames_at.setdefault(p2, []).append((u, n_into, mean_r[ci]))
                other = place(ch.end) if side == 0 else place(ch.start)
                queue.append(other)
    info["trunks"] = trunks
    # closed chains: RMF around, holonomy spread along the loop, square symmetry used
    for ci, ch in enumerate(chains):
        if not ch.closed or ci in contracted:
            continue
        up0 = perpendicular(ch.tangents[0])
        P = np.concatenate([ch.centers, ch.centers[:1]])
        T = np.concatenate([ch.tangents, ch.tangents[:1]])
        ups = rotation_minimizing_ups(P, T, up0)
        t0 = T[0]
        end_up = ups[-1]
        w0 = np.cross(t0, up0)
        phi = float(np.arctan2(end_up @ w0, end_up @ up0))  # end frame angle relative to start
        # reduce by the square's 90-degree symmetry: ring shift s, residual in (-45, 45]
        q = int(np.round(phi / (np.pi / 2)))
        resid = phi - q * np.pi / 2
        frac = np.concatenate([ch.x, [ch.curve.length]]) / ch.curve.length
        out = np.empty_like(ups)
        for i in range(len(ups)):
            ang = -resid * frac[i]
            t = T[i]
            u = ups[i]
            out[i] = u * np.cos(ang) + np.cross(t, u) * np.sin(ang)
        ch.ups = out[:-1]
        ch.shift = (-q) % 4
        info.setdefault("loop_twist_deg", []).append(round(float(np.degrees(resid)), 3))


def _branch_sections(graph: VascularGraph, chains, contracted) -> dict[int, BranchSections]:
    out = {}
    for ci, ch in enumerate(chains):
        if ci in contracted:
            continue
        for pc in ch.pieces:
            b = graph.branches[pc.branch]
            sel = (ch.x > pc.s0) & (ch.x < pc.s1)
            x = ch.x[sel]
            span = max(pc.s1 - pc.s0, 1e-12)
            sb = (x - pc.s0) / span * b.length if pc.forward else (pc.s1 - x) / span * b.length
            cen, tan, up, rad = ch.centers[sel], ch.tangents[sel], ch.ups[sel], ch.radii[sel]
            if not pc.forward:
                sb, cen, tan, up, rad = sb[::-1], cen[::-1], -tan[::-1], up[::-1], rad[::-1]
            _add_ends(out, b, sb, cen, tan, up, rad)
    # branches fully inside a contracted chain: just their two end nodes
    for ci in contracted:
        for pc in chains[ci].pieces:
            b = graph.branches[pc.branch]
            _add_ends(out, b, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    return out


def _add_ends(out, b, sb, cen, tan, up, rad):
    t0 = b.points[1] - b.points[0]
    t1 = b.points[-1] - b.points[-2]
    t0 /= max(np.linalg.norm(t0), 1e-300)
    t1 /= max(np.linalg.norm(t1), 1e-300)
    u0 = up[0] if len(up) else perpendicular(t0)
    u1 = up[-1] if len(up) else perpendicular(t1)
    u0 = u0 - (u0 @ t0) * t0
    u1 = u1 - (u1 @ t1) * t1
    out[b.id] = BranchSections(
        b.id,
        np.concatenate([[0.0], sb, [b.length]]),
        np.vstack([b.points[:1], cen, b.points[-1:]]),
        np.vstack([t0, tan, t1]),
        np.vstack([u0 / np.linalg.norm(u0), up, u1 / np.linalg.norm(u1)]),
        np.concatenate([[b.radii[0]], rad, [b.radii[-1]]]),
    )
