"""Guidewire navigation: a path through the vessel graph and a drive that follows it.

* :func:`plan_path` finds the route from the inlet to a target through the graph (Dijkstra over
  branch lengths) and returns a :class:`VesselPath`: the lumen centreline polyline of the route
  (from the scene's ``vessel.npz`` round cones, mm), its arc length, radius and branch per vertex,
  and the joints it passes. Targets (:func:`resolve_target`): a vessel end by node id (``3``,
  ``"end_3"``), by the graph's end name (``graph.attrs["end_names"]``), or a point ``(x, y, z)``
  in the graph's millimetres (projected onto the nearest branch). :func:`reachable_ends` lists the
  ends a wire of a given radius and length can reach; the default target is the farthest of them.
* :class:`Driver` pushes at the inlet actuator (a force-limited speed) and rolls the shaped tip's
  rest bend toward the path ahead (at a joint: the branch to take), with the stop conditions
  ``reached`` (the tip within ``target_tol_mm`` of the target, default ``max(2 mm, r)``),
  ``stuck`` (``max_retries`` recoveries: a wrong turn at a joint or into a vessel off the route,
  or no progress over ``stuck_window_steps``, each answered by a short retract and a retry with
  the tip rolled another way, and a route around a place that failed ``site_retries`` times),
  ``escaped`` (a wire point outside the wall by more than the wire radius; see
  :mod:`vascsim.harness`), ``unstable`` and ``budget``. :func:`choose_tip` picks a tip shape for
  a route from its sharpest steered turn (:func:`route_turns`). See ``docs/navigation.md``.
* :func:`pose_wire_along` sets the wire's joints so that its capsule chain follows a polyline
  (chord by chord), for tests and scripted starts.
* :func:`stabilise_servos` makes the inlet velocity servos safe to integrate (see there).
"""

from __future__ import annotations

import bisect
import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from recon.errors import InputError

__all__ = ["VesselPath", "plan_path", "resolve_target", "reachable_ends", "branch_polylines", "DriveParams",
           "route_turns", "choose_tip",
           "Driver", "pose_wire_along", "stabilise_servos", "restore_servos", "STOP_REASONS"]

STOP_REASONS = ("reached", "stuck", "escaped", "unstable", "budget")
MM = 1e-3


# ----------------------------------------------------------------------------- the graph route
def branch_polylines(lumen: dict) -> dict:
    """Per branch id: ``(points (m, 3) mm, radii (m,) mm, s (m,) mm)`` from source to target, from the
    ``lumen_*`` arrays of ``vessel.npz`` (consecutive round cones of one branch, by segment)."""
    out = {}
    br = np.asarray(lumen["lumen_branch"])
    for b in np.unique(br):
        sel = np.nonzero(br == b)[0]
        sel = sel[np.argsort(np.asarray(lumen["lumen_segment"])[sel], kind="stable")]
        p0, p1 = np.asarray(lumen["lumen_p0"])[sel], np.asarray(lumen["lumen_p1"])[sel]
        r0, r1 = np.asarray(lumen["lumen_r0"])[sel], np.asarray(lumen["lumen_r1"])[sel]
        pts = np.vstack([p0, p1[-1:]])
        rad = np.concatenate([r0, r1[-1:]])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(p1 - p0, axis=1))])
        out[int(b)] = (pts, rad, s)
    return out


@dataclass
class VesselPath:
    """A route from the inlet to a target (all mm).

    Attributes
    ----------
    points : (m, 3) float64     centreline polyline from the inlet end to the target
    s : (m,) float64            arc length along it
    radius : (m,) float64       lumen radius at each vertex
    branch : (m,) int64         branch id of each vertex
    branches : list[int]        branch ids in order
    nodes : list[int]           graph nodes in order (inlet first; a point target adds none)
    joints : list[tuple]        ``(s, node, steer)`` of every joint passed; ``steer``: the route
                                turns sharply there, or another branch that does not lead to the
                                target leaves close to the route's turn
    target : (3,) float64       the target point (the last vertex)
    target_label : str
    """

    points: np.ndarray
    s: np.ndarray
    radius: np.ndarray
    branch: np.ndarray
    branches: list
    nodes: list
    joints: list
    target: np.ndarray
    target_label: str = ""

    def __post_init__(self):
        # the chords, once per path (the drive projects the tip on it every step), and the arc lengths,
        # radii and points as Python floats (the drive's per-step lookups; NumPy's call overhead is
        # more than their arithmetic)
        self._ab = np.diff(self.points, axis=0)
        self._l2 = np.einsum("ij,ij->i", self._ab, self._ab)
        self._l2_div = np.where(self._l2 > 0, self._l2, 1.0)
        self._lists = None          # (s, radius, points) as floats, made on the first lookup

    def _floats(self):
        if self._lists is None:
            self._lists = (self.s.tolist(), self.radius.tolist(), [tuple(q) for q in self.points.tolist()])
        return self._lists

    @property
    def length_mm(self) -> float:
        return float(self.s[-1])

    def at(self, s: float) -> np.ndarray:
        """The point at arc length ``s`` (clamped to the path)."""
        return np.array(self.at_xyz(s))

    def at_xyz(self, s: float) -> tuple:
        """:meth:`at` as a tuple of three floats."""
        S, _, P = self._floats()
        s = min(max(float(s), 0.0), S[-1])
        i = min(max(bisect.bisect_right(S, s) - 1, 0), len(S) - 2)
        s0, s1 = S[i], S[i + 1]
        ds = s1 - s0
        t = 0.0 if ds <= 0 else (s - s0) / ds
        u = 1 - t
        a, b = P[i], P[i + 1]
        return (u * a[0] + t * b[0], u * a[1] + t * b[1], u * a[2] + t * b[2])

    def radius_at(self, s: float) -> float:
        """The lumen radius at arc length ``s``: linear between the vertices, clamped at the ends
        (``np.interp``'s rule, in floats)."""
        S, R, _ = self._floats()
        x = float(s)
        if x != x:
            return math.nan
        if x > S[-1]:
            return R[-1]
        if x < S[0]:
            return R[0]
        j = bisect.bisect_right(S, x) - 1
        if j >= len(S) - 1:
            return R[-1]
        if S[j] == x:
            return R[j]
        return (R[j + 1] - R[j]) / (S[j + 1] - S[j]) * (x - S[j]) + R[j]

    def project(self, p, *, lo: float = -np.inf, hi: float = np.inf) -> tuple[float, float]:
        """``(s, distance)`` of the nearest path point to ``p`` with ``lo <= s <= hi``."""
        S = self.s
        i0 = max(0, int(S.searchsorted(lo, side="right")) - 1)
        i1 = min(len(S) - 1, int(S.searchsorted(hi, side="left")) + 1)
        if i1 <= i0:
            i0, i1 = max(0, i1 - 1), min(len(S) - 1, i0 + 1)
        a, ab, l2 = self.points[i0:i1], self._ab[i0:i1], self._l2[i0:i1]
        t = np.einsum("ij,ij->i", np.asarray(p, float) - a, ab) / self._l2_div[i0:i1]
        np.minimum(np.maximum(t, 0.0, out=t), 1.0, out=t)
        c = a + t[:, None] * ab - p
        d2 = np.einsum("ij,ij->i", c, c)
        k = int(d2.argmin())
        s = float(S[i0 + k] + t[k] * math.sqrt(float(l2[k])))
        return min(max(s, lo), hi), math.sqrt(float(d2[k]))


def _adjacency(graph):
    """node -> [(neighbour, branch)], sorted by (branch, neighbour) (the order Dijkstra relaxes in)."""
    adj = {n: [] for n in graph.nodes}
    for b in graph.branches.values():
        adj[b.source].append((b.target, b.id))
        adj[b.target].append((b.source, b.id))
    return {n: sorted(e, key=lambda x: (x[1], x[0])) for n, e in adj.items()}


def _dijkstra(graph, lengths, start, *, adj=None, sources=None):
    """Shortest distances by branch length from ``start`` (or from several ``sources``: node ->
    initial cost), and the predecessors ``node -> (node before, branch)``."""
    adj = adj if adj is not None else _adjacency(graph)
    dist = dict(sources) if sources is not None else {start: 0.0}
    prev = {}
    heap = sorted((d, n) for n, d in dist.items())
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist.get(u, np.inf):
            continue
        for v, b in adj[u]:
            nd = d + lengths[b]
            if nd < dist.get(v, np.inf) - 1e-12:
                dist[v] = nd
                prev[v] = (u, b)
                heapq.heappush(heap, (nd, v))
    return dist, prev


def _route_cache(graph, cache):
    """The per-graph part of a planning cache (a dict the caller keeps between :func:`plan_path`
    calls on the same graph): adjacency, Dijkstra trees from a start, distances to a target."""
    if cache is None:
        return {"adj": _adjacency(graph)}
    if cache.get("graph") is not graph:
        cache.clear()
        cache.update(graph=graph, adj=_adjacency(graph))
    return cache


def resolve_target(graph, target, *, inlet_node: int):
    """``("node", id, label)`` or ``("point", (3,) mm, label)`` from a target spec (see module docs)."""
    ends = [n for n in graph.ends() if n != inlet_node]
    names = {str(v).lower(): int(k) for k, v in dict(graph.attrs.get("end_names", {}) or {}).items()}
    if isinstance(target, (tuple, list, np.ndarray)):
        p = np.asarray(target, float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(f"target={target!r}: a point target needs 3 finite coordinates in mm")
        # a point target lies in or near the vessels (the route ends where it comes closest to it)
        pts = np.concatenate([b.points for b in graph.branches.values()])
        rmax = float(max(b.radii.max() for b in graph.branches.values()))
        gap = float(np.sqrt(((pts - p) ** 2).sum(axis=1).min()))
        reach = max(20.0, 5.0 * rmax)
        if gap > reach:
            raise InputError(f"target={target!r}: the point is {gap:.4g} mm from the nearest vessel centerline "
                             f"(at most {reach:g} mm expected; coordinates are the graph's, in mm)")
        return ("point", p, "point " + ",".join(f"{x:g}" for x in p))
    if isinstance(target, (int, np.integer)):
        key = int(target)
    else:
        t = str(target).strip()
        parts = t.split(",")
        if len(parts) == 3:
            try:
                p = np.array([float(x) for x in parts])
            except ValueError:
                raise InputError(f"target={target!r}: expected x,y,z in mm, an end id or an end name") from None
            return resolve_target(graph, p, inlet_node=inlet_node)
        low = t.lower()
        if low in names:
            key = names[low]
        else:
            low = low.removeprefix("end_").removeprefix("end")
            try:
                key = int(low)
            except ValueError:
                raise InputError(f"target={target!r}: not an end id (ends: {sorted(ends)}) or end name "
                                 f"({sorted(names)}), nor x,y,z in mm") from None
    if key not in graph.nodes:
        raise InputError(f"target={target!r}: graph has no node {key} (ends: {sorted(ends)})")
    if key == inlet_node:
        raise InputError(f"target={target!r}: node {key} is the inlet")
    label = next((k for k, v in names.items() if v == key), f"end_{key}")
    return ("node", key, label)


def plan_path(graph, lumen: dict, *, inlet_node: int, target, via_branch: int | None = None,
              polylines: dict | None = None, cache: dict | None = None, avoid=()) -> VesselPath:
    """Shortest route (by branch length) from ``inlet_node`` to ``target`` (see :func:`resolve_target`),
    through ``via_branch`` when given (the shortest route that runs along that branch).
    ``polylines``: :func:`branch_polylines` of ``lumen`` if already at hand. ``cache``: a dict kept
    by the caller between calls on the same graph (re-planning through many branches of a large
    tree then costs one shortest-path search each, not one per joint of the route). ``avoid``:
    branch ids the route must not use (a place where the wire failed; the planning cache is not
    used then)."""
    polys = polylines if polylines is not None else branch_polylines(lumen)
    missing = [b for b in graph.branches if b not in polys]
    if missing:
        raise InputError(f"lumen: no round cones for branches {missing[:5]} of the graph")
    if inlet_node not in graph.nodes:
        raise InputError(f"inlet_node={inlet_node!r}: not a node of the graph")
    true_lengths = {b: float(polys[b][2][-1]) for b in graph.branches}
    lengths = true_lengths
    if avoid:
        lengths = {b: (np.inf if b in avoid else L) for b, L in true_lengths.items()}
        cache = None
    kind, value, label = resolve_target(graph, target, inlet_node=inlet_node)
    goal_cost = _goal_costs(graph, polys, true_lengths, kind, value, label)   # node -> (cost to target, tail)
    if avoid and kind == "point":
        goal_cost = {n: c for n, c in goal_cost.items() if c[1] is None or c[1][0] not in avoid}
        if not goal_cost:
            raise InputError(f"target {label}: on an avoided branch")
    rc = _route_cache(graph, cache)
    adj = rc["adj"]
    gkey = ("goal", kind, tuple(np.asarray(value, float).ravel().tolist()) if kind == "point" else value)
    if gkey not in rc:   # distance from every node to the target (undirected graph: search from the target)
        rc[gkey] = _dijkstra(graph, lengths, None, adj=adj, sources={n: c for n, (c, _) in goal_cost.items()})[0]
    to_goal = rc[gkey]
    if via_branch is None:
        seq, bseq, tail = _best_route(graph, lengths, inlet_node, goal_cost, label, adj=adj)
    else:
        if via_branch not in graph.branches:
            raise InputError(f"via_branch={via_branch!r}: not a branch of the graph")
        br = graph.branches[via_branch]
        fkey = ("from", inlet_node)
        if fkey not in rc:
            rc[fkey] = _dijkstra(graph, lengths, inlet_node, adj=adj)
        d0, p0 = rc[fkey]
        best = None
        for u, v in ((br.source, br.target), (br.target, br.source)):
            if u not in d0:
                continue
            try:
                s2, b2, t2 = _best_route(graph, lengths, v, goal_cost, label, banned=via_branch, adj=adj)
            except InputError:
                continue
            cost = d0[u] + lengths[via_branch] + sum(lengths[x] for x in b2) + goal_cost[s2[-1]][0]
            if best is None or cost < best[0]:
                best = (cost, _unwind(p0, inlet_node, u), u, v, s2, b2, t2)
        if best is None:
            raise InputError(f"target {label}: no route through branch {via_branch}")
        _, (s1, b1), u, v, s2, b2, t2 = best
        seq, bseq, tail = s1 + s2, b1 + [via_branch] + b2, t2
    if not all(np.isfinite(lengths[b]) for b in bseq):
        raise InputError(f"target {label}: no route that avoids branches {sorted(avoid)}")
    return _assemble(graph, polys, true_lengths, seq, bseq, tail, label, to_goal)


def _goal_costs(graph, polys, lengths, kind, value, label):
    """For the target: node -> (remaining length from the node to the target, tail or None), where a
    point target adds a partial branch ``(branch, from-node, s_end)``."""
    if kind == "node":
        return {value: (0.0, None)}
    p = value
    best = None
    for b, (pts, rad, s) in polys.items():
        a, c = pts[:-1], pts[1:]
        ab = c - a
        l2 = np.einsum("ij,ij->i", ab, ab)
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.where(l2 > 0, l2, 1), 0, 1)
        q = a + t[:, None] * ab
        dd = np.linalg.norm(q - p, axis=1)
        k = int(np.argmin(dd))
        if best is None or dd[k] < best[0]:
            best = (dd[k], b, float(s[k] + t[k] * math.sqrt(l2[k])))
    _, b, sb = best
    br = graph.branches[b]
    L = lengths[b]
    out = {br.source: (sb, (b, br.source, sb))}
    c = (L - sb, (b, br.target, L - sb))
    if br.target not in out or c[0] < out[br.target][0]:
        out[br.target] = c
    return out


def _unwind(prev, start, goal):
    seq, bseq = [goal], []
    while seq[-1] != start:
        u, b = prev[seq[-1]]
        bseq.append(b)
        seq.append(u)
    return seq[::-1], bseq[::-1]


def _best_route(graph, lengths, start, goal_cost, label, banned=None, adj=None):
    lens = lengths
    if banned is not None:
        lens = dict(lengths)
        lens[banned] = np.inf
    dist, prev = _dijkstra(graph, lens, start, adj=adj)
    cands = [(dist[n] + c, n) for n, (c, _) in goal_cost.items() if n in dist and np.isfinite(dist[n])]
    if not cands:
        raise InputError(f"target {label}: not connected to node {start}")
    _, goal = min(cands)
    seq, bseq = _unwind(prev, start, goal)
    return seq, bseq, goal_cost[goal][1]


def _leave_dir(polys, graph, b, node, dist_mm):
    """Unit direction leaving ``node`` along branch ``b``, over ``dist_mm``."""
    pts, rad, s = polys[b]
    if graph.branches[b].source != node:
        pts, s = pts[::-1], s[-1] - s[::-1]
    q = _interp_polyline(pts, s, min(dist_mm, s[-1]))
    d = q - pts[0]
    n = np.linalg.norm(d)
    return d / n if n > 0 else d


def _assemble(graph, polys, lengths, seq, bseq, tail, label, to_goal):
    pts_l, rad_l, br_l = [], [], []
    deg = graph.degrees()

    def add(b, frm, s_end=None):
        pts, rad, s = polys[b]
        forward = graph.branches[b].source == frm
        if not forward:
            pts, rad, s = pts[::-1], rad[::-1], s[-1] - s[::-1]
        if s_end is not None:
            k = int(np.searchsorted(s, s_end, side="right"))
            k = max(1, min(k, len(s)))
            end_pt = _interp_polyline(pts, s, s_end)
            pts = np.vstack([pts[:k], end_pt[None]])
            rad = np.concatenate([rad[:k], [float(np.interp(s_end, s, rad))]])
        if pts_l and np.linalg.norm(pts_l[-1][-1] - pts[0]) < 1e-9:
            pts, rad = pts[1:], rad[1:]
        pts_l.append(pts)
        rad_l.append(rad)
        br_l.append(np.full(len(pts), b, np.int64))

    for i, b in enumerate(bseq):
        add(b, seq[i])
    if tail is not None:
        add(tail[0], tail[1], tail[2])
    if not pts_l:
        raise InputError(f"target {label}: the route is empty")
    P = np.vstack(pts_l)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(P, axis=0), axis=1) > 1e-9])
    P = P[keep]
    R = np.concatenate(rad_l)[keep]
    B = np.concatenate(br_l)[keep]
    S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    # joints passed, and whether the tip has to be turned there: where the route turns by more
    # than 35 degrees, or another branch (one that does not lead to the target about as well)
    # leaves within 30 degrees of the turn the route takes
    outs = list(bseq[1:]) + ([tail[0]] if tail is not None else [])
    joints = []
    acc = 0.0
    total = float(S[-1])
    for i, b in enumerate(bseq):
        acc += lengths[b]
        node = seq[i + 1]
        if deg.get(node, 0) < 2 or i >= len(outs):
            continue
        b_out = outs[i]
        r = float(np.interp(acc, S, R))
        look = max(2.0, 2.0 * r)
        t_in = -_leave_dir(polys, graph, b, node, look)
        ang_out = math.acos(float(np.clip(t_in @ _leave_dir(polys, graph, b_out, node, look), -1, 1)))
        steer = ang_out > math.radians(35)   # a sharp turn needs the tip pointed into it anyway
        for alt in sorted(set(graph.out_branches(node) + graph.in_branches(node))):
            if alt in (b, b_out):
                continue
            ang = math.acos(float(np.clip(t_in @ _leave_dir(polys, graph, alt, node, look), -1, 1)))
            if ang > ang_out + math.radians(30):
                continue
            if _leads_there(graph, lengths, node, alt, to_goal, total - acc):
                continue
            steer = True
        joints.append((acc, int(node), steer))
    branches = list(bseq) + ([tail[0]] if tail is not None else [])
    return VesselPath(points=P, s=S, radius=R, branch=B, branches=[int(b) for b in branches],
                      nodes=[int(n) for n in seq], joints=joints, target=P[-1].copy(), target_label=label)


def _leads_there(graph, lengths, node, alt, to_goal, remaining, slack=1.25):
    """Whether leaving ``node`` along ``alt`` still reaches the target within ``slack`` times the
    remaining route length (a loop's other arm): no need to avoid it. ``to_goal``: node -> the
    shortest distance from it to the target."""
    br = graph.branches[alt]
    other = br.target if br.source == node else br.source
    best = to_goal.get(other, np.inf)
    return lengths[alt] + best <= slack * max(remaining, 1e-9)


def _interp_polyline(pts, s, x):
    x = float(np.clip(x, s[0], s[-1]))
    i = int(np.clip(np.searchsorted(s, x, side="right") - 1, 0, len(s) - 2))
    ds = s[i + 1] - s[i]
    t = 0.0 if ds <= 0 else (x - s[i]) / ds
    return (1 - t) * pts[i] + t * pts[i + 1]


def reachable_ends(graph, lumen: dict, *, inlet_node: int, wire_radius_mm: float, wire_length_mm: float,
                   clearance_factor: float = 1.25) -> list[tuple[int, float]]:
    """Ends a wire can reach: connected to the inlet, lumen radius along the route at least
    ``clearance_factor`` times the wire radius, route no longer than the wire. Returns
    ``[(node, route length mm), ...]`` sorted by decreasing length."""
    out = []
    polys = branch_polylines(lumen)
    cache = {}
    for n in graph.ends():
        if n == inlet_node:
            continue
        try:
            p = plan_path(graph, lumen, inlet_node=inlet_node, target=int(n), polylines=polys, cache=cache)
        except InputError:
            continue
        if p.radius.min() >= clearance_factor * wire_radius_mm and p.length_mm <= wire_length_mm:
            out.append((int(n), p.length_mm))
    out.sort(key=lambda e: (-e[1], e[0]))
    return out


def route_turns(path: VesselPath) -> list[tuple[float, int, float, bool]]:
    """``(s mm, node, turn degrees, steer)`` at every joint of the route: the angle between the
    route's direction over ``max(2, 2 r)`` before the joint and after it."""
    out = []
    for s_j, node, steer in path.joints:
        r = path.radius_at(s_j)
        look = max(2.0, 2.0 * r)
        a = path.at(s_j) - path.at(s_j - look)
        b = path.at(s_j + look) - path.at(s_j)
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        ang = 0.0 if na <= 0 or nb <= 0 else math.degrees(math.acos(float(np.clip(a @ b / (na * nb), -1, 1))))
        out.append((float(s_j), int(node), ang, bool(steer)))
    return out


def choose_tip(path: VesselPath) -> str:
    """The tip shape (:data:`scenes.guidewire.TIP_SHAPES`) for a route: an angled tip bent at least
    as much as the sharpest turn the tip has to be pointed into (the joints where it steers), so
    that the rolled tip can point into the branch: ``angled45`` up to 45 degrees, ``angled60`` up
    to 60, ``angled90`` beyond."""
    turns = [a for _, _, a, steer in route_turns(path) if steer]
    worst = max(turns, default=0.0)
    if worst <= 45.0:
        return "angled45"
    if worst <= 60.0:
        return "angled60"
    return "angled90"


# ----------------------------------------------------------------------------- model helpers
def stabilise_servos(model, *, prefix: str = "wire/") -> dict:
    """Make the wire's force-limited velocity servos safe to step.

    A velocity servo ``force = kv (ctrl - v)`` whose force is clamped to ``forcerange`` is
    integrated implicitly by MuJoCo only while it is not clamped. On a light wire a clamped force
    over one step changes the joint speed by ``h F_max / m``, far more than the control range
    (``h 2 N / 2.8 g = 0.7 m/s`` against ``0.05 m/s`` for the 0.035" preset), and the servo then
    chatters between the two force limits (the wire advances about ten times faster than
    commanded). Where that can happen, this sets ``kv = F_max / (2 c_max)`` (so the servo cannot
    exceed its force limit anywhere in its control range) and drops the clamp, keeping the servo
    implicit. Returns ``{actuator name: {"kv": (old, new), "forcerange": old}}`` for
    :func:`restore_servos`; an empty dict when nothing needed a change.
    """
    import mujoco

    changed = {}
    M = np.zeros((model.nv, model.nv))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mujoco.mj_fullM(model, data, M)
    for a in range(model.nu):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or ""
        if not name.startswith(prefix) or model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            continue
        kv = -float(model.actuator_biasprm[a, 2])
        if kv <= 0 or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_AFFINE or not model.actuator_forcelimited[a]:
            continue
        fmax = float(np.abs(model.actuator_forcerange[a]).max())
        cmax = float(np.abs(model.actuator_ctrlrange[a]).max()) if model.actuator_ctrllimited[a] else np.inf
        dof = int(model.jnt_dofadr[int(model.actuator_trnid[a, 0])])
        m_j = float(M[dof, dof])
        if not np.isfinite(cmax) or model.opt.timestep * fmax / max(m_j, 1e-300) <= cmax:
            continue
        new_kv = fmax / (2.0 * cmax)
        if new_kv >= kv:
            continue
        changed[name] = {"kv": (kv, new_kv), "forcerange": model.actuator_forcerange[a].tolist(),
                         "gain": float(model.actuator_gainprm[a, 0]),
                         "why": f"clamped force moves the joint {model.opt.timestep * fmax / m_j:.3g} per step, "
                                f"control range {cmax:g}"}
        model.actuator_gainprm[a, 0] = new_kv
        model.actuator_biasprm[a, 2] = -new_kv
        model.actuator_forcelimited[a] = 0
    return changed


def restore_servos(model, changed: dict) -> None:
    """Undo :func:`stabilise_servos`."""
    for name, c in changed.items():
        a = model.actuator(name).id
        model.actuator_gainprm[a, 0] = c["gain"]
        model.actuator_biasprm[a, 2] = -c["kv"][0]
        model.actuator_forcelimited[a] = 1


def _wire_joints(model, chain):
    """Bend joints of the wire, base to tip: list of (body index in chain, [joint ids])."""
    out = []
    for i, b in enumerate(chain.bodies):
        j0, nj = int(model.body_jntadr[b]), int(model.body_jntnum[b])
        js = [j for j in range(j0, j0 + nj) if j not in (chain.push_joint, chain.spin_joint)]
        out.append((i, js))
    return out


def tip_segments(model, chain) -> int:
    """Number of distal capsules whose joints have a non-zero spring reference (the shaped tip);
    a tenth of the wire when none has."""
    ref = model.qpos_spring
    n = 0
    for i, js in reversed(_wire_joints(model, chain)):
        if any(abs(ref[model.jnt_qposadr[j]]) > 1e-12 for j in js if model.jnt_type[j] == 3):
            n += 1
        elif n:
            break
    return n if n else max(1, chain.n // 10)


def pose_wire_along(model, data, chain, polyline_mm, *, push_mm: float | None = None) -> float:
    """Set the wire's joints so its capsules follow ``polyline_mm`` (``(m, 3)``, mm) chord by chord.

    The wire base stays on its mount (the push joint slides along the inlet tangent): capsules
    before the polyline's first point lie straight along the mount axis; from there each capsule
    end is put on the polyline, one segment length further (intersection of a sphere of the
    segment length with the polyline). ``push_mm`` sets the push joint (default: so that the wire
    ends at the end of the polyline, or as far as it reaches). Hinge pairs (x then y) and ball
    joints are supported. Returns the push joint value in mm. Calls ``mj_kinematics``.
    """
    import mujoco

    P = np.asarray(polyline_mm, float)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 2:
        raise InputError(f"polyline_mm: shape {P.shape}, expected (m >= 2, 3)")
    if chain.push_joint < 0:
        raise InputError("the wire has no push joint to place it with")
    data.qpos[:] = model.qpos0
    mujoco.mj_kinematics(model, data)
    base0 = data.xpos[chain.bodies[0]] / MM
    axis = data.xmat[chain.bodies[0]].reshape(3, 3)[:, 2].copy()
    seg = 2.0 * chain.half_length_m / MM
    # arc length of the polyline
    sl = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    a0 = float((P[0] - base0) @ axis)  # distance along the mount axis to the polyline start
    if push_mm is None:
        push_mm = float(a0 + sl[-1] - seg.sum())
    qa = int(model.jnt_qposadr[chain.push_joint])
    data.qpos[qa] = push_mm * MM
    # targets: the chain's joint points
    pts = [base0 + push_mm * axis]
    on_line, k = False, 0
    for i in range(chain.n):
        cur = pts[-1]
        L = seg[i]
        if not on_line:
            nxt = cur + L * axis
            if (nxt - P[0]) @ axis >= 0:  # crosses the start of the polyline: join it
                on_line = True
                k = 0
                nxt = _sphere_polyline(cur, L, P, 0) or (nxt, 0)
                nxt, k = nxt
        else:
            hit = _sphere_polyline(cur, L, P, k)
            if hit is None:
                d = P[-1] - P[-2]
                nxt = cur + L * d / np.linalg.norm(d)
            else:
                nxt, k = hit
        pts.append(np.asarray(nxt, float))
    pts = np.asarray(pts)
    # joint angles from the directions
    R_parent = data.xmat[chain.bodies[0]].reshape(3, 3).copy()  # base frame (before spin)
    if chain.spin_joint >= 0:
        data.qpos[int(model.jnt_qposadr[chain.spin_joint])] = 0.0
    joints = _wire_joints(model, chain)
    for i in range(chain.n):
        u = pts[i + 1] - pts[i]
        u = u / np.linalg.norm(u)
        if i == 0:
            continue  # the base capsule lies along the mount axis
        ul = R_parent.T @ u
        js = joints[i][1]
        types = [int(model.jnt_type[j]) for j in js]
        if types == [3, 3]:
            ax0 = model.jnt_axis[js[0]]
            ax1 = model.jnt_axis[js[1]]
            b = math.asin(float(np.clip(ul[0], -1, 1)))
            a = math.atan2(-ul[1], ul[2])
            if not (np.allclose(ax0, [1, 0, 0]) and np.allclose(ax1, [0, 1, 0])):
                raise InputError("pose_wire_along: hinge pairs must turn about x then y")
            data.qpos[model.jnt_qposadr[js[0]]] = a
            data.qpos[model.jnt_qposadr[js[1]]] = b
            R_rel = _rx(a) @ _ry(b)
        elif types == [1]:
            q = _quat_z_to(ul)
            data.qpos[model.jnt_qposadr[js[0]]:model.jnt_qposadr[js[0]] + 4] = q
            R_rel = _quat_mat(q)
        else:
            raise InputError(f"pose_wire_along: unsupported joints {types} on wire body {i}")
        R_parent = R_parent @ R_rel
    mujoco.mj_kinematics(model, data)
    return float(push_mm)


def _sphere_polyline(c, L, P, k):
    """First point at distance L from c on the polyline P beyond vertex index k: (point, index)."""
    for j in range(k, len(P) - 1):
        a, b = P[j], P[j + 1]
        d = b - a
        A = d @ d
        if A <= 0:
            continue
        f = a - c
        B = 2 * f @ d
        C = f @ f - L * L
        disc = B * B - 4 * A * C
        if disc < 0:
            continue
        sq = math.sqrt(disc)
        for t in sorted(((-B + sq) / (2 * A), (-B - sq) / (2 * A)), reverse=True):
            if 0.0 <= t <= 1.0 and (np.linalg.norm(a + t * d - c) - L) ** 2 < 1e-12 + 1e-9 * L * L:
                return a + t * d, j
    return None


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(b):
    c, s = math.cos(b), math.sin(b)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _quat_z_to(u):
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, u)
    c = float(z @ u)
    if np.linalg.norm(v) < 1e-12:
        return np.array([1.0, 0, 0, 0]) if c > 0 else np.array([0.0, 1.0, 0, 0])
    q = np.array([1.0 + c, *v])
    return q / np.linalg.norm(q)


def _quat_mat(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# ----------------------------------------------------------------------------- the drive
@dataclass(frozen=True)
class DriveParams:
    """How the wire is driven (SI speeds, lengths in mm, durations in steps).

    push_speed_m_s : float       insertion speed at the inlet
    slow_factor : float          speed fraction while the tip is turned away from the path near a joint
    hold_steps : int             at most this long, wait at a joint's entrance for the tip to turn
    spin_gain_per_s : float      spin rate per radian of tip heading error (rad/s per rad)
    lookahead_mm : float or None how far ahead on the path the tip aims (default 2.5 local radii, >= 2 mm)
    steer_min_frac : float       steer only where the path ahead leaves the tip axis by this fraction
    preview_radii : float        start aiming at the next joint's branch this many local radii
                                 (plus the lookahead) before the joint
    target_tol_mm : float or None reached when the tip is this close to the target (default max(2 mm, r),
                                 r the target vessel's radius: stEVE counts 5 mm, CathSim 4 mm)
    stuck_window_steps : int     no progress of at least ``stuck_progress_mm`` in this many steps = stuck
    stuck_progress_mm : float
    retract_mm : float           pull back this far (plus a local radius) in a recovery
    max_retries : int            recoveries before the run stops as stuck
    roll : str                   ``"tip"``: roll the shaped tip's rest bend about its axis (a torque-
                                 transmitting wire whose tip follows the hub; the default), ``"hub"``:
                                 turn the whole wire at the inlet with the spin servo
    push_boost_per_s : float     integral gain of the push on the hub's speed error (the command rises
                                 up to the control limit where the wire resists)
    astray_steps : int           steps with the tip in another vessel than the route's = a wrong turn
    site_retries : int           recoveries at one place before a route around it is taken
    tip_force_limit_n : float    above this wall force on the tip, pull back gently until it halves
    settle_steps : int           steps at the start with no push while gravity and the shaped tip's
                                 spring reference ramp up from zero (the wire is built straight and
                                 unloaded; loading it at once drops it onto the sheath)
    """

    push_speed_m_s: float = 0.03
    slow_factor: float = 0.3
    hold_steps: int = 600
    spin_gain_per_s: float = 8.0
    lookahead_mm: float | None = None
    steer_min_frac: float = 0.15
    preview_radii: float = 4.0
    target_tol_mm: float | None = None
    stuck_window_steps: int = 300
    stuck_progress_mm: float = 0.5
    retract_mm: float = 4.0
    max_retries: int = 12
    settle_steps: int = 200
    roll: str = "tip"
    push_boost_per_s: float = 20.0
    astray_steps: int = 20
    site_retries: int = 3
    tip_force_limit_n: float = 0.8

    def __post_init__(self):
        if self.roll not in ("tip", "hub"):
            raise InputError(f"roll={self.roll!r}: expected 'tip' or 'hub'")
        if not (self.push_speed_m_s > 0 and math.isfinite(self.push_speed_m_s)):
            raise InputError(f"push_speed_m_s={self.push_speed_m_s!r}: expected a positive speed in m/s")
        for f in ("stuck_window_steps", "max_retries", "settle_steps"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 0):
                raise InputError(f"{f}={v!r}: expected an integer >= 0")


@dataclass
class DriveState:
    s_tip: float = 0.0
    s_best: float = -np.inf
    best_step: int = 0
    retries: int = 0
    phase: str = "settle"        # settle | advance | retract
    held: int = 0                # steps spent waiting at a joint for the tip to turn
    retract_to: float = 0.0
    spin_bias: float = 0.0
    roll_offset: float = 0.0     # aim this far (rad, about the route) off the route's turn, after a failure
    offset_until: float = 0.0    # ... until the tip is past this arc length (mm)
    astray: int = 0              # consecutive steps with the tip in another vessel than the route's
    reason: str | None = None


class Driver:
    """Pushes and turns the wire along a :class:`VesselPath` through a monitor's steps.

    ``Driver(monitor, path, params, seed=0, replan=None, graph=None, polylines=None)``: with the
    graph and its :func:`branch_polylines` it tells when the tip entered another branch than the
    route's at a joint (and backs out, turns and tries again); ``replan(branch)`` returns a route
    through that branch (or None): when the tip enters a branch off the route that also leads to
    the target (a loop's other arm), the drive switches to it instead of backing out.
    Call :meth:`control` once per step before stepping
    (it sets ``data.ctrl``) and :meth:`observe` with the step's :class:`~vascsim.harness.WallContacts`
    after; :attr:`done` / :attr:`reason` say when and why it stopped.
    """

    def __init__(self, monitor, path: VesselPath, params: DriveParams = DriveParams(), *, seed: int = 0,
                 replan=None, graph=None, polylines=None, reroute=None):
        import mujoco

        self.mon, self.path, self.p = monitor, path, params
        self.replan = replan          # branch id -> VesselPath through it (or None), for loops
        self.reroute = reroute        # frozenset of branches to avoid -> another VesselPath (or None)
        self._route_set = set(path.branches)
        self._site_fails = {}         # failures per place along the route (arc length bucket)
        self._avoid = set()
        self.events = []              # every recovery: step, arc length, why, branch
        self._tip_site = mujoco.mj_name2id(monitor.model, mujoco.mjtObj.mjOBJ_SITE, monitor.chain.prefix + "wire_tip")
        self.graph = graph            # with polylines (branch_polylines): tells a wrong turn at a joint
        self.polylines = polylines or {}
        self._alts, self._alts_path = None, None
        self.switches = 0
        m = monitor.model
        self.chain = monitor.chain
        if self.chain.push_actuator < 0:
            raise InputError(f"the wire ({self.chain.prefix}) has no push actuator")
        self.rng = np.random.default_rng(seed)
        self.state = DriveState()
        self.steps = 0
        self.n_tip = tip_segments(m, self.chain)
        # which way the shaped tip bends in its parent frame: rest angles about +x bend toward -y
        k0 = max(1, self.chain.n - self.n_tip)
        js = [j for j in _wire_joints(m, self.chain)[k0][1] if m.jnt_type[j] == 3]
        ref = [float(m.qpos_spring[m.jnt_qposadr[j]]) * float(m.jnt_axis[j][0]) for j in js]
        self._bend_sign = 1.0 if (sum(ref) >= 0) else -1.0
        r_t = path.radius_at(path.length_mm)
        self.tol = params.target_tol_mm if params.target_tol_mm is not None else max(2.0, r_t)
        self._spring_ref = m.qpos_spring.copy()
        self._bend_qpos = np.array([m.jnt_qposadr[j] for _, js in _wire_joints(m, self.chain) for j in js
                                    if m.jnt_type[j] == 3], int)       # hinges (ball references are quaternions)
        self._ramp = params.settle_steps > 0
        self._gravity = m.opt.gravity.copy()
        if self._ramp:  # load the wire gently: no drop onto the sheath, no snap of the shaped tip
            m.qpos_spring[self._bend_qpos] = 0.0
            m.opt.gravity[:] = 0.0
        # the shaped tip's hinge pairs (x then y) and their rest bends, for rolling the tip (DriveParams.roll)
        tip_x, tip_y, amp = [], [], []
        for _, js in _wire_joints(m, self.chain)[k0:]:
            h = [j for j in js if m.jnt_type[j] == 3]
            if len(h) == 2 and np.allclose(m.jnt_axis[h[0]], [1, 0, 0]) and np.allclose(m.jnt_axis[h[1]], [0, 1, 0]):
                tip_x.append(int(m.jnt_qposadr[h[0]]))
                tip_y.append(int(m.jnt_qposadr[h[1]]))
                amp.append(float(self._spring_ref[m.jnt_qposadr[h[0]]]))
        self._tip_x, self._tip_y, self._tip_amp = np.array(tip_x, int), np.array(tip_y, int), np.array(amp)
        self.roll_mode = params.roll if (params.roll == "hub" or len(tip_x)) else "hub"
        if self.roll_mode == "hub" and self.chain.spin_actuator < 0:
            self.roll_mode = "none"
        self.roll = 0.0               # the tip's roll about its own axis (roll="tip"), rad
        self._boost = 0.0             # the push command's integral share (m/s)
        self._tip_force = 0.0         # the wall's force on the shaped tip in the last step (N)
        self._easing = False
        self._tip_pts = 2 * self.n_tip + 1
        self._push_dof = int(m.jnt_dofadr[self.chain.push_joint]) if self.chain.push_joint >= 0 else -1
        self._spin_sign = 0.0         # the last turning direction (kept through the +-pi flip of the error)
        # a random initial roll of the shaped tip (the seed's effect)
        phi0 = float(self.rng.uniform(-math.pi, math.pi))
        if self.roll_mode == "tip":
            self.roll = phi0
            self._apply_roll(0.0 if self._ramp else 1.0)
        elif self.chain.spin_joint >= 0:
            qa = int(m.jnt_qposadr[self.chain.spin_joint])
            monitor.data.qpos[qa] = phi0
        self.series = {k: [] for k in ("s_tip_mm", "ctrl_push", "ctrl_spin", "heading_error_rad", "phase")}

    @property
    def done(self) -> bool:
        return self.state.reason is not None

    @property
    def reason(self):
        return self.state.reason

    def finish(self) -> None:
        """Restore the spring reference if the run stopped during the settle ramp."""
        m = self.mon.model
        m.qpos_spring[self._bend_qpos] = self._spring_ref[self._bend_qpos]
        m.opt.gravity[:] = self._gravity

    def _apply_roll(self, f: float = 1.0) -> None:
        """Turn the shaped tip's rest bend by :attr:`roll` about the tip's own axis (``f``: the
        settle ramp's share of the bend): a hinge pair's reference angles ``(a cos roll, a sin roll)``
        bend toward ``(sin roll, -cos roll)`` of the parent frame instead of ``-y``."""
        if not len(self._tip_x):
            return
        qs = self.mon.model.qpos_spring
        qs[self._tip_x] = f * self._tip_amp * math.cos(self.roll)
        qs[self._tip_y] = f * self._tip_amp * math.sin(self.roll)

    def _tip_geometry(self, data, ax):
        """The unit direction the shaped tip bends toward, seen across the unit direction ``ax``
        (three floats each): from the shaft body's own frame (the tip's rest bend turns about that
        frame's x axis toward its -y; the hinge chain has no twist, so the frame carries the wire's
        roll), projected off ``ax``."""
        ch = self.chain
        k0 = max(1, ch.n - self.n_tip)                 # first capsule of the shaped tip
        R = data.xmat[ch.bodies[k0 - 1]].tolist()      # row-major 3 x 3: the y axis is R[1], R[4], R[7]
        g = -self._bend_sign
        if self.roll_mode == "tip":     # the rest bend turned by the roll: toward sin(roll) x - cos(roll) y
            c, sn = math.cos(self.roll), math.sin(self.roll)
            bx, by, bz = (-g * sn * R[0] + g * c * R[1], -g * sn * R[3] + g * c * R[4], -g * sn * R[6] + g * c * R[7])
        else:
            bx, by, bz = g * R[1], g * R[4], g * R[7]
        c = bx * ax[0] + by * ax[1] + bz * ax[2]
        bx, by, bz = bx - c * ax[0], by - c * ax[1], bz - c * ax[2]
        nb = math.sqrt(bx * bx + by * by + bz * bz)
        return (bx / nb, by / nb, bz / nb) if nb > 1e-9 else (bx, by, bz)

    def _ctrl_max(self, m):
        """The push and spin control limits (read at the first control: the drive never changes them)."""
        if getattr(self, "_ctrl_lim", None) is None:
            ch = self.chain
            push_max = (float(np.abs(m.actuator_ctrlrange[ch.push_actuator]).max())
                        if m.actuator_ctrllimited[ch.push_actuator] else np.inf)
            spin_max = (float(np.abs(m.actuator_ctrlrange[ch.spin_actuator]).max())
                        if ch.spin_actuator >= 0 and m.actuator_ctrllimited[ch.spin_actuator] else 2 * math.pi)
            self._ctrl_lim = (push_max, spin_max)
        return self._ctrl_lim

    def control(self) -> None:
        st, p, d, ch = self.state, self.p, self.mon.data, self.chain
        m = self.mon.model
        push_max, spin_max = self._ctrl_max(m)
        push, spin, err = 0.0, 0.0, 0.0
        settling = st.phase == "settle"
        if settling:
            x = min(1.0, (self.steps + 1) / max(1, p.settle_steps))
            f = x * x * (3.0 - 2.0 * x)                 # smoothstep: no jerk at either end
            m.qpos_spring[self._bend_qpos] = f * self._spring_ref[self._bend_qpos]
            if self.roll_mode == "tip":
                self._apply_roll(f)
            m.opt.gravity[:] = f * self._gravity
            if self.steps + 1 >= p.settle_steps:
                st.phase = "advance"
                st.best_step = self.steps
        else:
            r_loc = self.path.radius_at(st.s_tip)
            look = p.lookahead_mm if p.lookahead_mm is not None else max(2.0, 2.5 * r_loc)
            # aim at the branch after the next joint when it is close, else along the path ahead
            preview = p.preview_radii * r_loc + look
            nxt = [js for js, _, steer in self.path.joints if steer and js >= st.s_tip - r_loc]
            s_ref = nxt[0] if nxt and nxt[0] - st.s_tip <= preview else st.s_tip
            near_joint = s_ref != st.s_tip
            # the turn the route takes there, across the vessel's direction before it (in floats:
            # NumPy's call overhead on 3-vectors is most of this function's time)
            hx, hy, hz = self.path.at_xyz(s_ref)
            qx, qy, qz = self.path.at_xyz(s_ref - max(1.0, r_loc))
            ax = (hx - qx, hy - qy, hz - qz)
            na = max(math.sqrt(ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]), 1e-12)
            ax = (ax[0] / na, ax[1] / na, ax[2] / na)
            bx, by, bz = self._tip_geometry(d, ax)
            fx, fy, fz = self.path.at_xyz(s_ref + look)
            u = (fx - hx, fy - hy, fz - hz)
            c = u[0] * ax[0] + u[1] * ax[1] + u[2] * ax[2]
            ux, uy, uz = u[0] - c * ax[0], u[1] - c * ax[1], u[2] - c * ax[2]
            nb = math.sqrt(bx * bx + by * by + bz * bz)
            nu = math.sqrt(ux * ux + uy * uy + uz * uz)
            if nb > 1e-6 and nu > p.steer_min_frac * math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]):
                cr = (by * uz - bz * uy, bz * ux - bx * uz, bx * uy - by * ux)
                err = math.atan2(ax[0] * cr[0] + ax[1] * cr[1] + ax[2] * cr[2],
                                 bx * ux + by * uy + bz * uz)
                if st.roll_offset:
                    err = math.remainder(err + st.roll_offset, 2 * math.pi)
                spin = p.spin_gain_per_s * err
                # near +-pi the error's sign flips with every wobble: keep turning the way it was turning
                if abs(err) > 0.8 * math.pi and self._spin_sign != 0.0 and spin * self._spin_sign < 0:
                    spin = -spin
        if spin != 0.0:
            self._spin_sign = 1.0 if spin > 0 else -1.0
        if not settling:
            speed = min(p.push_speed_m_s, push_max)
            holding = False
            if near_joint and abs(err) > math.pi / 4:
                speed *= p.slow_factor
                # at the joint's entrance: stop and turn the tip first (for a while at most)
                if s_ref - st.s_tip < 1.5 * r_loc and st.held < p.hold_steps:
                    speed, holding = 0.0, True
            st.held = st.held + 1 if holding else (0 if not near_joint else st.held)
            if self.path.length_mm - st.s_tip < 3 * self.tol:
                speed *= 0.5
            if st.phase == "advance":
                # a speed asked of a force-limited hand: the servo's force is kv (ctrl - v), so where
                # the wire resists, the command rises (up to the control limit) until the hub moves at
                # the speed asked (integral action; no force beyond the servo's limit)
                if speed > 0 and self._push_dof >= 0:
                    v = float(d.qvel[self._push_dof])
                    self._boost = min(max(self._boost + float(m.opt.timestep) * p.push_boost_per_s * (speed - v), 0.0),
                                      max(push_max - speed, 0.0))
                else:
                    self._boost = 0.0
                push = speed + self._boost
                # a hand that feels the tip pressed too hard eases off until it is let go
                if self._tip_force > p.tip_force_limit_n:
                    self._easing = True
                elif self._tip_force < 0.5 * p.tip_force_limit_n:
                    self._easing = False
                if self._easing:
                    self._boost = 0.0
                    push = -0.25 * min(p.push_speed_m_s, push_max)
                if holding:
                    st.best_step = self.steps          # waiting for the turn is not being stuck
                elif self.steps - st.best_step > p.stuck_window_steps // 3:
                    push = push_max   # no progress: push as hard as the servo can (force = kv * ctrl at stall)
            else:  # retract, turning the tip to the next aim already
                self._boost = 0.0
                push = -min(p.push_speed_m_s, push_max)
        push = min(max(float(push), -push_max), push_max)
        spin = min(max(float(spin), -spin_max), spin_max)
        d.ctrl[ch.push_actuator] = push
        if self.roll_mode == "tip" and not settling:
            # the tip's rest bend turns at the commanded rate; the hub holds still
            self.roll = math.remainder(self.roll + spin * float(m.opt.timestep), 2 * math.pi)
            self._apply_roll(1.0)
            if ch.spin_actuator >= 0:
                d.ctrl[ch.spin_actuator] = 0.0
        elif ch.spin_actuator >= 0:
            d.ctrl[ch.spin_actuator] = spin
        self.series["ctrl_push"].append(push)
        self.series["ctrl_spin"].append(spin if ch.spin_actuator >= 0 else 0.0)
        self.series["heading_error_rad"].append(err)
        self.series["phase"].append({"settle": 0, "advance": 1, "retract": 2}[st.phase])

    def _joint_alternatives(self):
        """Per joint of the route: (s, radius, node point, [(branch, a, ab, |ab|^2)]) with the other
        branches' centrelines near the joint as segments (for :meth:`_off_route`)."""
        out = []
        if self.graph is None or not self.polylines:
            return out
        for s_j, node, _ in self.path.joints:
            r_j = self.path.radius_at(s_j)
            c = np.asarray(self.graph.nodes[node], float)
            alts = []
            for b in sorted(set(self.graph.out_branches(node) + self.graph.in_branches(node))):
                if b in self.path.branches or b not in self.polylines:
                    continue
                pts, _, sb = self.polylines[b]
                if np.linalg.norm(pts[-1] - c) < np.linalg.norm(pts[0] - c):
                    pts, sb = pts[::-1], sb[-1] - sb[::-1]
                k = int(np.searchsorted(sb, 6.0 * r_j + 10.0)) + 2
                pts = pts[:k]
                a = pts[:-1]
                ab = pts[1:] - a
                alts.append((b, a, ab, np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)))
            out.append((s_j, r_j, c, alts))
        return out

    def _off_route(self, T, s, dist):
        """The branch the tip entered instead of the route's at the joint just passed: the tip is
        out of the joint's ball (1.5 joint radii) and closer to that branch's centreline than to
        the route's by a quarter radius. None while it follows the route."""
        if self._alts is None or self._alts_path is not self.path:
            self._alts, self._alts_path = self._joint_alternatives(), self.path
        for s_j, r_j, c, alts in self._alts:
            if not (s_j - r_j <= s <= s_j + 6.0 * r_j + 10.0):     # the stretch of the route past the joint
                continue
            dc = T - c
            if dc @ dc < (1.5 * r_j) ** 2:
                return None
            for b, a, ab, l2 in alts:
                t = np.clip(np.einsum("ij,ij->i", T - a, ab) / l2, 0.0, 1.0)
                q = a + t[:, None] * ab - T
                if math.sqrt(float(np.einsum("ij,ij->i", q, q).min())) + 0.25 * r_j < dist:
                    return b
        return None

    def observe(self, wc) -> None:
        st, p = self.state, self.p
        self.steps += 1
        T = wc.position_mm[-1]
        win_lo = st.s_tip - 10.0
        win_hi = st.s_tip + 10.0 if self.steps > 1 else self.path.length_mm
        s, dist = self.path.project(T, lo=win_lo, hi=win_hi)
        r_loc = self.path.radius_at(s)
        on_path = dist <= r_loc + wc.radius_mm
        st.s_tip = s
        F = wc.applied_force_n if self.mon.mode == "query" else wc.native_force_n
        f = F[-self._tip_pts:].sum(axis=0)
        self._tip_force = math.sqrt(float(f @ f))
        self.series["s_tip_mm"].append(s)
        if not wc.stable:
            st.reason = "unstable"
            return
        if wc.escaped:
            st.reason = "escaped"
            return
        if math.dist(T, self.path.target) <= self.tol or (s >= self.path.length_mm - self.tol and on_path):
            st.reason = "reached"
            return
        if st.phase == "settle":
            return
        off = self._off_route(T, s, dist)
        # the tip in another vessel than the route's, away from any joint of the route: vessels that
        # touch or overlap (hand-traced trees are full of them) let it cross where the graph has no
        # joint; it is out of the route's own lumen and its nearest wall is another branch's
        b_tip = int(wc.branch[-1]) if len(wc.branch) else -1
        if off is None and b_tip >= 0 and b_tip not in self._route_set and dist > r_loc + wc.radius_mm:
            st.astray += 1
        else:
            st.astray = 0
        astray = st.astray >= p.astray_steps
        wrong = off is not None or astray or dist > 2.0 * r_loc + wc.radius_mm
        if off is not None and self.replan is not None:
            # the tip took another branch: keep going if that one also leads to the target (a loop)
            alt = self.replan(int(off))
            if alt is not None and alt.length_mm <= 1.25 * self.path.length_mm:
                self._switch(alt, T)
                return
        if st.phase == "advance":
            if s > st.s_best + p.stuck_progress_mm:
                st.s_best, st.best_step = s, self.steps
            if st.roll_offset != 0.0 and s > st.offset_until:
                st.roll_offset = 0.0          # past the place that failed: aim along the route again
            if wrong or self.steps - st.best_step > p.stuck_window_steps:
                self._recover(s, r_loc, "wrong_turn" if wrong else "stall", b_tip)
        elif st.phase == "retract":
            # back far enough, or pulled for a stall window (a bowed wire straightens before its tip moves)
            if s <= st.retract_to or self.steps - st.best_step > p.stuck_window_steps:
                st.phase = "advance"
                st.best_step = self.steps
                st.s_best = s

    def _switch(self, alt: "VesselPath", T) -> None:
        st, p = self.state, self.p
        self.path = alt
        self._route_set = set(alt.branches)
        self.switches += 1
        s, _ = alt.project(T)
        st.s_tip = s
        st.s_best, st.best_step = s, self.steps
        self.tol = p.target_tol_mm if p.target_tol_mm is not None else max(2.0, alt.radius_at(alt.length_mm))

    def _recover(self, s: float, r_loc: float, why: str, b_tip: int) -> None:
        """A wrong turn or a stall at the route's arc length ``s``: pull back a little behind the
        place, and come again with the tip rolled another way (a quarter turn, the other quarter,
        half a turn); after ``site_retries`` failures at one place, take another route to the
        target when the graph has one (a loop's other side), else stop as stuck after
        ``max_retries`` recoveries in all."""
        st, p = self.state, self.p
        site = max(st.s_best, s) if why == "stall" else s
        key = int(site // max(2.0, 2.0 * r_loc))
        n = self._site_fails.get(key, 0) + 1
        self._site_fails[key] = n
        self.events.append({"step": self.steps, "s_mm": round(float(site), 2), "why": why,
                            "branch": int(self.path.branch[min(int(np.searchsorted(self.path.s, site)), len(self.path.s) - 1)]),
                            "tip_branch": b_tip})
        if n > p.site_retries and self.reroute is not None:
            b_here = int(self.path.branch[min(int(np.searchsorted(self.path.s, site)), len(self.path.s) - 1)])
            self._avoid.add(b_here)
            alt = self.reroute(frozenset(self._avoid))
            if alt is not None:
                self._switch(alt, self.mon.data.site_xpos[self._tip_site] / MM if self._tip_site >= 0 else alt.points[0])
                self._site_fails.clear()
                st.phase = "retract"
                st.retract_to = max(0.0, min(st.s_tip, site) - (p.retract_mm + r_loc))
                st.roll_offset = 0.0
                st.best_step = self.steps
                return
        if st.retries >= p.max_retries:
            st.reason = "stuck"
            return
        st.retries += 1
        st.phase = "retract"
        st.retract_to = max(0.0, site - (p.retract_mm + r_loc))
        offsets = (0.5 * math.pi, -0.5 * math.pi, math.pi, 0.25 * math.pi, -0.25 * math.pi, 0.0)
        st.roll_offset = offsets[(n - 1) % len(offsets)]
        st.offset_until = site + 2.0 * r_loc + 2.0
        st.best_step = self.steps
