"""From a voxel skeleton to centerline branches, joints and ends (paper §2.1.3).

1. Voxel graph: skeleton voxels are 26-connected; voxels with one neighbour are
   ends, with three or more they form junction clusters (each cluster is one joint,
   at the cluster's mean position); runs of two-neighbour voxels between them are
   branches. A closed run with no joint (a ring) gets two nodes, so a loop is two
   branches between them.
2. Pruning: leaves (a branch with a free end) shorter than ``min_leaf_mm`` beyond the
   inscribed sphere of their joint are removed, and so are isolated lines shorter than
   ``min_leaf_mm``; joints left with two branches are merged away; repeated until stable.
3. Gap connection: free ends of different components closer than ``max_gap_mm``
   whose end tangents point at each other within ``max_gap_angle_deg`` are joined.
4. Ends on an open vessel are extended along their tangent to the segmentation's end.
5. Smoothing: each branch is smoothed by a Gaussian of ``smooth_sd_mm`` over its arc
   length (end points fixed, odd reflection so straight lines stay straight) and
   resampled every ``sample_mm``.

Everything is in physical millimetres of the volume (ITK/LPS). Radii at this
stage are the distance-map values (inscribed spheres); :mod:`recon.radius` replaces
them by the §2.1.4 estimate. Branch directions are arbitrary here; see
:mod:`recon.orientation`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .graph import VascularGraph

__all__ = ["CenterlineParams", "skeleton_to_graph", "prune_leaves", "collapse_bubbles", "connect_gaps",
           "smooth_branches", "merge_degree_two", "extend_open_ends"]


@dataclass(frozen=True)
class CenterlineParams:
    """Parameters of the centerline graph (defaults: paper §3.1).

    Attributes
    ----------
    min_leaf_mm : float
        Prune leaves shorter than this beyond their joint's inscribed sphere (paper: 5 mm).
    max_gap_mm : float
        Join free ends closer than this (paper: 2 mm).
    max_gap_angle_deg : float
        Joined ends' tangents must point at each other within this angle.
    tangent_mm : float
        Length of centerline used to estimate an end tangent.
    smooth_sd_mm : float or None
        Gaussian SD of the centerline smoothing over arc length; None = the largest voxel size.
    sample_mm : float or None
        Resampling step; None = half the smallest voxel size.
    extend_ends : bool
        Extend free ends along their tangent to the end of the segmentation.
    min_component_mm : float
        After gap joining, drop whole components whose total centreline is shorter than this
        (a free-floating piece of a thin vessel whose link to its tree the scan lost, a few
        millimetres from it: on a PARSE pulmonary tree scanned as CTA, five 5-8 mm pieces
        0.4-0.55 mm in radius, 3-7 mm from the tree). The longest component is always kept.
        Off (0) by default: the paper's phantom has a separate 7 mm thin tube that looks the
        same (5.4 mm of it found, 4.9 mm from the rest), and a real isolated vessel cannot be
        told from a lost fragment by the graph alone.
    """

    min_leaf_mm: float = 5.0
    max_gap_mm: float = 2.0
    max_gap_angle_deg: float = 30.0
    tangent_mm: float = 3.0
    smooth_sd_mm: float | None = None
    sample_mm: float | None = None
    extend_ends: bool = True
    min_component_mm: float = 0.0

    def __post_init__(self):
        for name in ("min_leaf_mm", "max_gap_mm", "tangent_mm", "min_component_mm"):
            if not getattr(self, name) >= 0:
                raise InputError(f"centerline.{name}={getattr(self, name)}: expected >= 0 (mm)")
        if not 0 <= self.max_gap_angle_deg <= 180:
            raise InputError(f"centerline.max_gap_angle_deg={self.max_gap_angle_deg}: expected 0..180")
        for name in ("smooth_sd_mm", "sample_mm"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise InputError(f"centerline.{name}={v}: expected > 0 (mm) or None")


_OFFSETS = np.array([(dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
                     if (dz, dy, dx) != (0, 0, 0)], dtype=np.int64)


def _voxel_adjacency(idx: np.ndarray, shape) -> list[np.ndarray]:
    """26-neighbour lists of skeleton voxels ``idx`` (n, 3) (z, y, x)."""
    flat = np.ravel_multi_index(idx.T, shape)
    order = np.argsort(flat)
    sflat = flat[order]
    nbrs_i, nbrs_j = [], []
    for off in _OFFSETS:
        q = idx + off
        ok = np.all((q >= 0) & (q < np.array(shape)), axis=1)
        qf = np.full(len(idx), -1, np.int64)
        qf[ok] = np.ravel_multi_index(q[ok].T, shape)
        pos = np.searchsorted(sflat, qf)
        pos = np.minimum(pos, len(sflat) - 1)
        hit = ok & (sflat[pos] == qf)
        nbrs_i.append(np.nonzero(hit)[0])
        nbrs_j.append(order[pos[hit]])
    ii = np.concatenate(nbrs_i)
    jj = np.concatenate(nbrs_j)
    srt = np.argsort(ii, kind="stable")
    ii, jj = ii[srt], jj[srt]
    starts = np.searchsorted(ii, np.arange(len(idx) + 1))
    return [jj[starts[k]:starts[k + 1]] for k in range(len(idx))]


def skeleton_to_graph(skeleton: np.ndarray, distance: np.ndarray, volume) -> VascularGraph:
    """Branches, joints and ends of a voxel skeleton.

    Parameters
    ----------
    skeleton : (nz, ny, nx) bool
    distance : (nz, ny, nx) float, mm
        Distance to the background (inscribed-sphere radius at each voxel).
    volume : recon.volume.Volume
        The grid (spacing, origin, direction) of ``skeleton``.

    Returns
    -------
    VascularGraph
        Points in physical mm; radii = ``distance``; node attribute table in
        ``graph.attrs["node_kind"]`` (``"end"``, ``"joint"``, ``"ring"``). Isolated skeleton
        voxels (components of one voxel) are left out and counted in
        ``graph.attrs["isolated_voxels"]``.
    """
    idx = np.argwhere(skeleton)
    g = VascularGraph()
    g.attrs["node_kind"] = {}
    if len(idx) == 0:
        g.attrs["isolated_voxels"] = 0
        return g
    adj = _voxel_adjacency(idx, skeleton.shape)
    deg = np.array([len(a) for a in adj])
    pos = volume.zyx_to_physical(idx.astype(np.float64))
    rad = np.asarray(distance, dtype=np.float64)[idx[:, 0], idx[:, 1], idx[:, 2]]

    # junction clusters: connected components of voxels with degree >= 3
    node_of = np.full(len(idx), -1, np.int64)
    toward: dict[int, int] = {}   # cluster voxel -> next voxel toward its cluster's node voxel

    def to_node(v) -> list:
        """Voxels from cluster voxel ``v`` to its node voxel (``[v]`` for a one-voxel node)."""
        out = [int(v)]
        while toward.get(out[-1], -1) >= 0:
            out.append(toward[out[-1]])
        return out
    jvox = np.nonzero(deg >= 3)[0]
    for v in jvox:
        if node_of[v] >= 0:
            continue
        stack = [v]
        members = []
        node_of[v] = -2
        while stack:
            a = stack.pop()
            members.append(a)
            for b in adj[a]:
                if deg[b] >= 3 and node_of[b] == -1:
                    node_of[b] = -2
                    stack.append(b)
        members = np.array(members)
        # the node sits on the member nearest the cluster's centroid, and each branch runs to
        # it through the cluster's voxels: a large cluster (a junction of many branches, a
        # blob's skeleton) would otherwise send straight spikes from its centroid to every
        # branch's first voxel, through the background
        centre = int(members[np.argmin(np.linalg.norm(pos[members] - pos[members].mean(axis=0), axis=1))])
        nid = g.add_node(pos[centre])
        g.attrs["node_kind"][nid] = "joint"
        node_of[members] = nid
        if len(members) > 1:
            inset = set(int(m) for m in members)
            toward[centre] = -1
            queue = [centre]
            for a in queue:                       # breadth-first: parents toward the centre
                for b in adj[a]:
                    b = int(b)
                    if b in inset and b not in toward:
                        toward[b] = a
                        queue.append(b)
    for v in np.nonzero(deg == 1)[0]:
        nid = g.add_node(pos[v])
        g.attrs["node_kind"][nid] = "end"
        node_of[v] = nid
    node_radius = {}
    for v in np.nonzero(node_of >= 0)[0]:
        node_radius[int(node_of[v])] = max(node_radius.get(int(node_of[v]), 0.0), rad[v])

    visited = np.zeros(len(idx), bool)  # degree-2 voxels already on a branch
    seen_steps = set()  # (node voxel, first voxel) pairs already traced

    def trace(start_vox, first):
        """Walk from node voxel ``start_vox`` through ``first`` until a node voxel."""
        path = [first]
        prev, cur = start_vox, first
        while node_of[cur] < 0:
            visited[cur] = True
            nxt = [b for b in adj[cur] if b != prev and not (node_of[b] < 0 and visited[b])]
            # prefer continuing to a node voxel that is not where we came from
            if not nxt:
                return path, None
            if len(nxt) > 1:
                nodes = [b for b in nxt if node_of[b] >= 0]
                nxt = nodes or nxt
            prev, cur = cur, nxt[0]
            path.append(cur)
        return path, cur

    for v in np.nonzero(node_of >= 0)[0]:
        nid = int(node_of[v])
        for w in adj[v]:
            if node_of[w] == nid and g.attrs["node_kind"][nid] == "joint":
                continue  # inside the same junction cluster
            if (v, w) in seen_steps:
                continue
            if node_of[w] < 0 and visited[w]:
                continue
            seen_steps.add((v, w))
            path, end_vox = trace(v, w)
            if end_vox is None:
                continue
            seen_steps.add((end_vox, path[-2] if len(path) >= 2 else v))
            tgt = int(node_of[end_vox])
            inner = path[:-1]
            if tgt == nid and len(inner) < 2:
                continue  # a tiny loop inside a junction cluster
            head = to_node(v)[::-1]            # node voxel ... v
            tail = to_node(end_vox)            # end_vox ... node voxel
            chain = head + list(inner) + tail
            pts = pos[chain]
            rr = rad[chain].copy()
            rr[0], rr[-1] = node_radius[nid], node_radius[tgt]
            if len(pts) == 2 and np.allclose(pts[0], pts[1]):
                continue
            _add_branch_split_loops(g, nid, tgt, pts, rr)

    # rings: closed runs of degree-2 voxels with no node
    for v in np.nonzero((deg == 2) & ~visited)[0]:
        if visited[v]:
            continue
        ring = [v]
        visited[v] = True
        prev, cur = -1, v
        while True:
            nxt = [b for b in adj[cur] if b != prev and not visited[b]]
            if not nxt:
                break
            prev, cur = cur, nxt[0]
            visited[cur] = True
            ring.append(cur)
        if len(ring) < 4:
            continue
        half = len(ring) // 2
        a = g.add_node(pos[ring[0]])
        b = g.add_node(pos[ring[half]])
        g.attrs["node_kind"][a] = g.attrs["node_kind"][b] = "ring"
        g.add_branch(a, b, pos[ring[:half + 1]], rad[ring[:half + 1]])
        g.add_branch(b, a, pos[ring[half:] + [ring[0]]], rad[ring[half:] + [ring[0]]])
    g.attrs["isolated_voxels"] = int(np.count_nonzero(deg == 0))
    return g


def _add_branch_split_loops(g: VascularGraph, a: int, b: int, pts, rr):
    """Add a branch; a self-loop is split in two at its middle (two branches, one ring node)."""
    if a != b:
        g.add_branch(a, b, pts, rr)
        return
    half = len(pts) // 2
    m = g.add_node(pts[half])
    g.attrs["node_kind"][m] = "ring"
    g.add_branch(a, m, pts[:half + 1], rr[:half + 1])
    g.add_branch(m, a, pts[half:], rr[half:])


# --------------------------------------------------------------------------- graph edits
def _incidence(g: VascularGraph):
    inc = {n: [] for n in g.nodes}
    for b in g.branches.values():
        inc.setdefault(b.source, []).append((b.id, 0))
        inc.setdefault(b.target, []).append((b.id, -1))
    return inc


def merge_degree_two(g: VascularGraph, *, keep: set | None = None) -> int:
    """Join the two branches at every node of degree 2 (in place); returns merges done.

    Nodes in ``keep`` and nodes whose two branches connect the same pair of nodes (a
    two-branch ring) are kept.
    """
    keep = keep or set()
    merged = 0
    changed = True
    while changed:
        changed = False
        inc = _incidence(g)
        for n, ends in inc.items():
            if n in keep or len(ends) != 2 or n not in g.nodes:
                continue
            (b1, e1), (b2, e2) = ends
            if b1 == b2:
                continue  # self-loop
            B1, B2 = g.branches[b1], g.branches[b2]
            o1 = B1.source if e1 == -1 else B1.target
            o2 = B2.source if e2 == -1 else B2.target
            if o1 == o2 or o1 == n or o2 == n:
                continue  # would make a self-loop: keep the ring's two nodes
            # orient B1 to end at n, B2 to start at n
            p1, r1 = (B1.points, B1.radii) if e1 == -1 else (B1.points[::-1], B1.radii[::-1])
            p2, r2 = (B2.points, B2.radii) if e2 == 0 else (B2.points[::-1], B2.radii[::-1])
            pts = np.vstack([p1, p2[1:]])
            rr = np.concatenate([r1, r2[1:]])
            attrs = dict(B1.attrs)
            del g.branches[b1], g.branches[b2]
            del g.nodes[n]
            g.attrs.get("node_kind", {}).pop(n, None)
            g.add_branch(o1, o2, pts, rr, branch_id=min(b1, b2), **attrs)
            merged += 1
            changed = True
            break
    return merged


def _component_of(g: VascularGraph) -> dict[int, int]:
    comp = {}
    for k, (nodes, _br) in enumerate(g.components()):
        for n in nodes:
            comp[n] = k
    return comp


def prune_leaves(g: VascularGraph, *, min_leaf_mm: float, keep: set | None = None) -> int:
    """Remove short leaves and short isolated lines (in place); returns branches removed.

    A leaf's length counts from the surface of its joint's inscribed sphere (the
    largest radius at the joint), so the half-width of a wide vessel does not make a
    noise spur look long. Repeats (with :func:`merge_degree_two`) until stable.
    """
    removed = 0
    keep = keep or set()
    while True:
        inc = _incidence(g)
        deg = {n: len(v) for n, v in inc.items()}
        node_r = {}
        for b in g.branches.values():
            node_r[b.source] = max(node_r.get(b.source, 0.0), float(b.radii[0]))
            node_r[b.target] = max(node_r.get(b.target, 0.0), float(b.radii[-1]))
        doomed = []
        for b in g.branches.values():
            ds, dt = deg[b.source], deg[b.target]
            if b.source == b.target:
                continue
            if ds == 1 and dt == 1:
                if b.length < min_leaf_mm and not ({b.source, b.target} & keep):
                    doomed.append(b.id)
            elif ds == 1 or dt == 1:
                free, joint = (b.source, b.target) if ds == 1 else (b.target, b.source)
                if free in keep:
                    continue
                if b.length - node_r.get(joint, 0.0) < min_leaf_mm:
                    doomed.append((b.id, joint))
        if not doomed:
            break
        # per joint keep at least... nothing special: remove all short leaves at once
        for d in doomed:
            bid = d if isinstance(d, int) else d[0]
            b = g.branches.pop(bid)
            removed += 1
            for n in (b.source, b.target):
                if not any(n in (o.source, o.target) for o in g.branches.values()):
                    g.nodes.pop(n, None)
                    g.attrs.get("node_kind", {}).pop(n, None)
        merge_degree_two(g, keep=keep)
    return removed


def drop_small_components(g: VascularGraph, *, min_mm: float) -> int:
    """Remove (in place) the components whose total branch length is below ``min_mm``, never the
    longest one; returns the branches removed."""
    if not min_mm > 0:
        return 0
    comps = [c for c in g.components() if c[1]]
    if len(comps) < 2:
        return 0
    lengths = [sum(g.branches[b].length for b in brs) for _n, brs in comps]
    longest = int(np.argmax(lengths))
    removed = 0
    for k, ((nodes, brs), L) in enumerate(zip(comps, lengths)):
        if k == longest or L >= min_mm:
            continue
        for b in brs:
            del g.branches[b]
            removed += 1
        for n in nodes:
            g.nodes.pop(n, None)
            g.attrs.get("node_kind", {}).pop(n, None)
    return removed


def collapse_bubbles(g: VascularGraph, *, max_mm: float) -> int:
    """Remove the extra branches of short parallel pairs (in place); returns branches removed.

    Two or more branches between the same two nodes, the longer ones shorter than
    ``max_mm``, enclose a tunnel through the segmentation a few voxels long (two touching
    thin tubes, a one-voxel hole in a thin tube), not a vessel loop: the shortest branch
    is kept. Rings of two branches longer than ``max_mm`` are left alone.
    """
    groups: dict[tuple[int, int], list[int]] = {}
    for b in g.branches.values():
        if b.source != b.target:
            groups.setdefault((min(b.source, b.target), max(b.source, b.target)), []).append(b.id)
    removed = 0
    for ids in groups.values():
        if len(ids) < 2:
            continue
        ids = sorted(ids, key=lambda i: g.branches[i].length)
        for i in ids[1:]:
            if g.branches[i].length < max_mm:
                del g.branches[i]
                removed += 1
    if removed:
        merge_degree_two(g)
    return removed


def _end_tangent(points: np.ndarray, at_start: bool, length_mm: float) -> np.ndarray:
    """Unit vector pointing out of the branch at one end, fitted over ``length_mm``."""
    p = points if at_start else points[::-1]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    k = max(2, int(np.searchsorted(s, length_mm)) + 1)
    q = p[:k]
    d = q[0] - q[1:].mean(axis=0) if len(q) > 1 else np.zeros(3)
    n = np.linalg.norm(d)
    return d / n if n > 0 else d


def connect_gaps(g: VascularGraph, *, max_gap_mm: float, max_angle_deg: float, tangent_mm: float) -> int:
    """Join free ends of different components that are close and point at each other.

    Pairs closer than ``max_gap_mm`` whose end tangents ``t_a``, ``t_b`` satisfy
    ``t_a . u >= cos(angle)`` and ``t_b . (-u) >= cos(angle)`` (``u`` from a to b; for
    gaps under a millimetre only ``-t_a . t_b`` is tested) are joined by a straight
    segment, closest pairs first, each end once. Returns the number of joins.
    """
    if max_gap_mm <= 0:
        return 0
    inc = _incidence(g)
    ends = [n for n, v in inc.items() if len(v) == 1]
    if len(ends) < 2:
        return 0
    comp = _component_of(g)
    info = {}
    for n in ends:
        bid, e = inc[n][0]
        b = g.branches[bid]
        info[n] = (_end_tangent(b.points, e == 0, tangent_mm), float(b.radii[0 if e == 0 else -1]))
    cosmax = math.cos(math.radians(max_angle_deg))
    P = np.array([g.nodes[n] for n in ends])
    from scipy.spatial import cKDTree

    pairs = cKDTree(P).query_pairs(max_gap_mm, output_type="ndarray")
    cands = []
    for i, j in pairs:
        a, b = ends[i], ends[j]
        if comp[a] == comp[b]:
            continue
        d = P[j] - P[i]
        dist = float(np.linalg.norm(d))
        ta, tb = info[a][0], info[b][0]
        if dist < 1.0:
            ok = -ta @ tb >= cosmax
        else:
            u = d / dist
            ok = ta @ u >= cosmax and tb @ (-u) >= cosmax
        if ok:
            cands.append((dist, a, b))
    cands.sort()
    used = set()
    joins = 0
    for dist, a, b in cands:
        if a in used or b in used:
            continue
        comp = _component_of(g)
        if comp[a] == comp[b]:
            continue
        used |= {a, b}
        ra, rb = info[a][1], info[b][1]
        pts = np.vstack([g.nodes[a], g.nodes[b]])
        if dist <= 1e-9:
            pts = np.vstack([g.nodes[a], g.nodes[a] + 1e-3, g.nodes[b]])
            g.add_branch(a, b, pts, [ra, 0.5 * (ra + rb), rb], gap_joined=True)
        else:
            g.add_branch(a, b, pts, [ra, rb], gap_joined=True)
        joins += 1
    if joins:
        merge_degree_two(g)
    return joins


def extend_open_ends(g: VascularGraph, mask: np.ndarray, volume, *, tangent_mm: float,
                     step_mm: float, max_factor: float = 2.0) -> int:
    """Straighten and extend free ends to the end of the vessel (in place); returns ends extended.

    Thinning stops a line about one radius short of a vessel's cut end (at the scan
    border or a cap), often bending toward a corner of the cut. The end's last part
    that lies within the inscribed sphere of its own points (arc length from the end
    below the point's radius) is cut off, and the line is extended along the tangent of
    what remains while it stays inside ``mask``, by at most ``max_factor`` times the end
    radius.
    """
    inc = _incidence(g)
    n_ext = 0
    shape = np.array(mask.shape)
    for n, v in inc.items():
        if len(v) != 1:
            continue
        bid, e = v[0]
        b = g.branches[bid]
        if b.source == b.target:
            continue
        # trim the end's cap region
        pts, rad = (b.points, b.radii) if e == 0 else (b.points[::-1], b.radii[::-1])
        s_end = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        inside_cap = s_end < rad
        k = int(np.argmin(inside_cap)) if not inside_cap.all() else len(pts)
        k = min(k, len(pts) // 2)
        if k > 0 and len(pts) - k >= 2:
            pts, rad = pts[k:], rad[k:]
            b.points, b.radii = (pts, rad) if e == 0 else (pts[::-1].copy(), rad[::-1].copy())
            g.nodes[n] = pts[0].copy()
        t = _end_tangent(b.points, e == 0, tangent_mm)
        r = float(b.radii[0 if e == 0 else -1])
        p0 = g.nodes[n]
        steps = int(max_factor * max(r, step_mm) / step_mm)
        added = []
        for k in range(1, steps + 1):
            q = p0 + t * (k * step_mm)
            ijk = np.rint(volume.physical_to_zyx(q)).astype(int)
            if np.any(ijk < 0) or np.any(ijk >= shape) or not mask[tuple(ijk)]:
                break
            added.append(q)
        if not added:
            continue
        ext = np.array(added)
        rr = np.full(len(ext), r)
        if e == 0:
            b.points = np.vstack([ext[::-1], b.points])
            b.radii = np.concatenate([rr, b.radii])
        else:
            b.points = np.vstack([b.points, ext])
            b.radii = np.concatenate([b.radii, rr])
        g.nodes[n] = ext[-1].copy()
        n_ext += 1
    return n_ext


def _resample(points: np.ndarray, values: np.ndarray, step: float):
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    total = s[-1]
    if total <= 0:
        return points[[0, -1]], values[[0, -1]]
    n = max(2, int(math.ceil(total / step)) + 1)
    si = np.linspace(0.0, total, n)
    keep = np.concatenate([[True], np.diff(s) > 0])
    s, points, values = s[keep], points[keep], values[keep]
    out = np.column_stack([np.interp(si, s, points[:, k]) for k in range(3)])
    return out, np.interp(si, s, values)


def _smooth_polyline(points: np.ndarray, sd_mm: float, step: float) -> np.ndarray:
    """Gaussian smoothing over arc length with fixed, oddly reflected end points."""
    from scipy.ndimage import gaussian_filter1d

    n = len(points)
    if n < 3 or sd_mm <= 0:
        return points
    sd = sd_mm / step
    pad = min(n - 1, int(4 * sd) + 1)
    head = 2 * points[0] - points[1:pad + 1][::-1]
    tail = 2 * points[-1] - points[-pad - 1:-1][::-1]
    ext = np.vstack([head, points, tail])
    sm = gaussian_filter1d(ext, sd, axis=0, mode="nearest")[pad:pad + n]
    sm[0], sm[-1] = points[0], points[-1]
    return sm


def smooth_branches(g: VascularGraph, *, sd_mm: float, sample_mm: float) -> None:
    """Resample every branch every ``sample_mm`` and smooth it by a Gaussian of ``sd_mm`` (in place)."""
    for b in g.branches.values():
        pts, rr = _resample(b.points, b.radii, sample_mm)
        pts = _smooth_polyline(pts, sd_mm, float(np.linalg.norm(pts[1] - pts[0])) if len(pts) > 1 else 1.0)
        b.points, b.radii = pts, rr
        b.points[0] = g.nodes[b.source]
        b.points[-1] = g.nodes[b.target]
