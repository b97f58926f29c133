"""The directed vascular graph: branches (centerline polylines with radii) between nodes.

A :class:`VascularGraph` holds

* nodes: id -> position, ``(3,) float64, mm``;
* branches: id -> :class:`Branch`, an ordered polyline from its ``source`` node to
  its ``target`` node (the flow direction) with a radius at every point.

Anything that the paper's §2.2.1 asks for is allowed: loops (cycles, e.g. the
circle of Willis), nodes with several parents and several children,
monofurcations (one branch in, one out), self-loops and several disconnected
trees. A node's *degree* counts branch ends that touch it (a self-loop counts
twice). Nodes of degree 1 are *ends*, nodes of degree >= 3 are *joints*.

All coordinates are physical millimetres. Volumes are converted at read time.
"""

from __future__ import annotations

import copy as _copy
from dataclasses import dataclass, field

import numpy as np

from .errors import GraphError

__all__ = ["Branch", "VascularGraph"]


@dataclass
class Branch:
    """One vessel branch.

    Attributes
    ----------
    id : int
    source, target : int
        Node ids; ``points[0]`` is at ``source``, ``points[-1]`` at ``target``.
    points : (n, 3) float64, mm
        Centerline samples in flow order, n >= 2.
    radii : (n,) float64, mm
        Lumen radius at each sample, > 0.
    attrs : dict
        Free-form extra fields (kept through graph.json).
    """

    id: int
    source: int
    target: int
    points: np.ndarray
    radii: np.ndarray
    attrs: dict = field(default_factory=dict)

    @property
    def length(self) -> float:
        """Arc length of the polyline, mm."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def arclength(self) -> np.ndarray:
        """Cumulative arc length at each point, ``(n,) float64, mm``, starting at 0."""
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])

    @property
    def mean_radius(self) -> float:
        """Length-weighted mean radius, mm."""
        s = self.arclength()
        if s[-1] <= 0:
            return float(self.radii.mean())
        return float(np.trapezoid(self.radii, s) / s[-1])

    def reversed(self) -> "Branch":
        """The same branch with its flow direction reversed."""
        return Branch(self.id, self.target, self.source, self.points[::-1].copy(),
                      self.radii[::-1].copy(), dict(self.attrs))


class VascularGraph:
    """Directed multigraph of vessel branches, in millimetres.

    Build it with :meth:`add_node` and :meth:`add_branch`, then call
    :meth:`validate` (the readers do). Node and branch ids are integers.
    """

    units = "mm"

    def __init__(self) -> None:
        self.nodes: dict[int, np.ndarray] = {}
        self.branches: dict[int, Branch] = {}
        self.attrs: dict = {}

    # ------------------------------------------------------------------ building
    def add_node(self, position, node_id: int | None = None) -> int:
        """Add a node at ``position`` ((3,) mm); returns its id."""
        if node_id is None:
            node_id = max(self.nodes, default=-1) + 1
        node_id = int(node_id)
        if node_id in self.nodes:
            raise GraphError(f"node id {node_id} is used twice")
        self.nodes[node_id] = np.asarray(position, dtype=np.float64).reshape(3).copy()
        return node_id

    def add_branch(self, source: int, target: int, points, radii, branch_id: int | None = None,
                   **attrs) -> int:
        """Add a branch from node ``source`` to node ``target``; returns its id.

        ``points`` is ``(n, 3)`` mm, ``radii`` ``(n,)`` mm (a scalar is broadcast).
        """
        if branch_id is None:
            branch_id = max(self.branches, default=-1) + 1
        branch_id = int(branch_id)
        if branch_id in self.branches:
            raise GraphError(f"branch id {branch_id} is used twice")
        pts = np.array(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise GraphError(f"branch {branch_id}: points must have shape (n, 3), got {pts.shape}")
        rad = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(pts),)).copy() \
            if np.ndim(radii) == 0 else np.array(radii, dtype=np.float64).reshape(-1)
        if len(rad) != len(pts):
            raise GraphError(f"branch {branch_id}: {len(pts)} points but {len(rad)} radii")
        self.branches[branch_id] = Branch(branch_id, int(source), int(target), pts, rad, dict(attrs))
        return branch_id

    def copy(self) -> "VascularGraph":
        return _copy.deepcopy(self)

    # ------------------------------------------------------------------ queries
    def out_branches(self, node: int) -> list[int]:
        """Ids of branches whose source is ``node``."""
        return [b.id for b in self.branches.values() if b.source == node]

    def in_branches(self, node: int) -> list[int]:
        """Ids of branches whose target is ``node``."""
        return [b.id for b in self.branches.values() if b.target == node]

    def incidence(self) -> dict[int, list[tuple[int, int]]]:
        """node -> list of ``(branch id, end)`` with end 0 (source side) or -1 (target side)."""
        inc: dict[int, list[tuple[int, int]]] = {n: [] for n in self.nodes}
        for b in self.branches.values():
            inc.setdefault(b.source, []).append((b.id, 0))
            inc.setdefault(b.target, []).append((b.id, -1))
        return inc

    def degree(self, node: int) -> int:
        return len(self.incidence().get(node, []))

    def degrees(self) -> dict[int, int]:
        return {n: len(v) for n, v in self.incidence().items()}

    def ends(self) -> list[int]:
        """Nodes of degree 1 (inlets and outlets)."""
        return [n for n, d in self.degrees().items() if d == 1]

    def joints(self) -> list[int]:
        """Nodes of degree >= 3."""
        return [n for n, d in self.degrees().items() if d >= 3]

    def shortest_paths(self, sources, *, lengths: dict | None = None, skip_branches=()):
        """Shortest distances along the centerlines, either way along a branch (Dijkstra).

        Parameters
        ----------
        sources : int, iterable of int, or dict node -> initial cost (mm)
        lengths : dict branch id -> length (mm), optional
            Default: each branch's polyline length.
        skip_branches : branch ids not to travel through

        Returns
        -------
        dist : dict node -> mm (reached nodes only)
        prev : dict node -> (previous node, branch id) on a shortest path
        """
        import heapq

        if isinstance(sources, dict):
            dist = {int(n): float(c) for n, c in sources.items()}
        elif isinstance(sources, (int, np.integer)):
            dist = {int(sources): 0.0}
        else:
            dist = {int(n): 0.0 for n in sources}
        skip = set(skip_branches)
        adj: dict[int, list] = {n: [] for n in self.nodes}
        for b in sorted(self.branches.values(), key=lambda b: b.id):
            if b.id in skip or b.source == b.target:
                continue
            w = float(lengths[b.id]) if lengths is not None else b.length
            adj[b.source].append((b.target, b.id, w))
            adj[b.target].append((b.source, b.id, w))
        prev: dict[int, tuple[int, int]] = {}
        heap = sorted((d, n) for n, d in dist.items())
        while heap:
            d, u = heapq.heappop(heap)
            if d > dist.get(u, np.inf):
                continue
            for v, bid, w in adj.get(u, ()):
                nd = d + w
                if nd < dist.get(v, np.inf) - 1e-12:
                    dist[v] = nd
                    prev[v] = (u, bid)
                    heapq.heappush(heap, (nd, v))
        return dist, prev

    def roots(self) -> list[int]:
        """Nodes with no incoming branch and at least one outgoing one."""
        has_in = {b.target for b in self.branches.values()}
        has_out = {b.source for b in self.branches.values()}
        return sorted(n for n in self.nodes if n in has_out and n not in has_in)

    def components(self) -> list[tuple[list[int], list[int]]]:
        """Connected components (ignoring direction): list of ``(node ids, branch ids)``."""
        parent = {n: n for n in self.nodes}

        def find(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for b in self.branches.values():
            ra, rb = find(b.source), find(b.target)
            if ra != rb:
                parent[ra] = rb
        groups: dict[int, tuple[list[int], list[int]]] = {}
        for n in sorted(self.nodes):
            groups.setdefault(find(n), ([], []))[0].append(n)
        for b in sorted(self.branches):
            groups[find(self.branches[b].source)][1].append(b)
        return list(groups.values())

    def cycle_count(self) -> int:
        """Independent cycles (first Betti number) of the undirected graph: E - V + C."""
        used = {b.source for b in self.branches.values()} | {b.target for b in self.branches.values()}
        comps = [c for c in self.components() if c[1]]
        return len(self.branches) - len(used) + len(comps)

    def total_length(self) -> float:
        """Sum of branch arc lengths, mm."""
        return float(sum(b.length for b in self.branches.values()))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds of all centerline points grown by their radii, mm."""
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for b in self.branches.values():
            lo = np.minimum(lo, (b.points - b.radii[:, None]).min(axis=0))
            hi = np.maximum(hi, (b.points + b.radii[:, None]).max(axis=0))
        return lo, hi

    # ------------------------------------------------------------------ edits
    def transformed(self, matrix=None, offset=None, scale: float = 1.0) -> "VascularGraph":
        """A copy mapped by ``x -> scale * (matrix @ x) + offset`` (radii times ``scale``).

        ``matrix`` must be a rotation (or None); used for orientation studies.
        """
        m = np.eye(3) if matrix is None else np.asarray(matrix, dtype=np.float64)
        t = np.zeros(3) if offset is None else np.asarray(offset, dtype=np.float64)
        g = self.copy()
        for n in g.nodes:
            g.nodes[n] = scale * (m @ g.nodes[n]) + t
        for b in g.branches.values():
            b.points = scale * (b.points @ m.T) + t
            b.radii = b.radii * scale
        return g

    def reverse_branch(self, branch_id: int) -> None:
        """Reverse the flow direction of one branch in place."""
        if branch_id not in self.branches:
            raise GraphError(f"branch {branch_id} does not exist")
        self.branches[branch_id] = self.branches[branch_id].reversed()

    def validate(self, *, merge_tol_mm: float = 1e-9) -> "VascularGraph":
        """Check the graph and normalise it in place; returns ``self``.

        * NaN/Inf coordinates or radii, non-positive radii and unknown node ids raise
          :class:`GraphError`, and so does a graph whose every branch has zero length;
        * consecutive duplicate points (zero-length segments) are merged;
        * a zero-length branch (all its points within ``merge_tol_mm`` of one point: a
          hand-traced child sample on its parent, also at a junction) is contracted: it is
          dropped and its two nodes become one (the source's id), so the branches of both
          meet there;
        * the end points of each branch are snapped onto its nodes;
        * isolated nodes (no branch) are dropped.
        """
        if not self.branches:
            raise GraphError("the graph has no branches")
        for n, p in self.nodes.items():
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise GraphError(f"node {n}: position {p.tolist()} is not a finite 3-vector")
        self._check_branch_fields()
        self._contract_zero_length(merge_tol_mm)
        for b in self.branches.values():
            pts = b.points.copy()
            pts[0] = self.nodes[b.source]
            pts[-1] = self.nodes[b.target]
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            keep = np.concatenate([[True], seg > merge_tol_mm])
            # keep the last point (it is the target node) in place of its duplicate
            if not keep[-1]:
                last_kept = np.nonzero(keep)[0][-1]
                keep[last_kept] = last_kept == 0
                keep[-1] = True
            pts, rad = pts[keep], b.radii[keep]
            if len(pts) < 2 or np.linalg.norm(pts[-1] - pts[0]) <= merge_tol_mm and len(pts) < 3:
                raise GraphError(
                    f"branch {b.id}: fewer than 2 distinct points (source {b.source}, target {b.target})")
            if b.source == b.target:
                # a self-loop encloses nothing unless its points span a plane (one that runs
                # out and back along a line has no direction to put its cross-sections in)
                c = pts - pts.mean(axis=0)
                sv = np.linalg.svd(c, compute_uv=False) if len(pts) >= 3 else np.zeros(2)
                if not sv[1] > 1e-6 * max(float(sv[0]), merge_tol_mm):
                    raise GraphError(
                        f"branch {b.id}: a self-loop at node {b.source} whose points lie on one line "
                        "(it must go around something)")
            b.points, b.radii = pts, rad
        used = {b.source for b in self.branches.values()} | {b.target for b in self.branches.values()}
        self.nodes = {n: p for n, p in self.nodes.items() if n in used}
        return self

    def _check_branch_fields(self) -> None:
        """The per-branch refusals that come before any geometry (missing nodes, NaN, radii)."""
        for b in self.branches.values():
            if b.source not in self.nodes:
                raise GraphError(f"branch {b.id}: source node {b.source} does not exist")
            if b.target not in self.nodes:
                raise GraphError(f"branch {b.id}: target node {b.target} does not exist")
            if b.points.ndim != 2 or b.points.shape[1:] != (3,) or b.radii.shape != (len(b.points),):
                raise GraphError(f"branch {b.id}: points {b.points.shape} and radii {b.radii.shape} "
                                 "must be (n, 3) and (n,)")
            if not np.all(np.isfinite(b.points)):
                raise GraphError(f"branch {b.id}: points contain NaN or Inf")
            if not np.all(np.isfinite(b.radii)):
                raise GraphError(f"branch {b.id}: radii contain NaN or Inf")
            if np.any(b.radii <= 0):
                i = int(np.argmin(b.radii))
                raise GraphError(f"branch {b.id}: radius {b.radii[i]:g} mm at point {i} is not positive")

    def _contract_zero_length(self, tol: float) -> None:
        """Drop the branches whose points (ends snapped onto their nodes) all lie within ``tol``
        of each other, merging each one's target node into its source (union-find, so chains of
        them collapse onto one node); the other branches are re-pointed and their end points
        snapped onto the kept node."""
        zero = []
        for b in self.branches.values():
            pts = np.vstack([self.nodes[b.source], b.points, self.nodes[b.target]])
            if float(np.linalg.norm(pts - pts[0], axis=1).max()) <= tol:
                zero.append(b.id)
        if not zero:
            return
        if len(zero) == len(self.branches):
            b = self.branches[zero[0]]
            raise GraphError(f"the graph has no branch of positive length: branch {b.id} has fewer than 2 "
                             f"distinct points (source {b.source}, target {b.target})")
        parent = {n: n for n in self.nodes}

        def find(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for bid in zero:
            b = self.branches.pop(bid)
            ra, rb = find(b.source), find(b.target)
            if ra != rb:
                parent[rb] = ra
        for b in self.branches.values():
            b.source, b.target = find(b.source), find(b.target)
            b.points = b.points.copy()
            b.points[0], b.points[-1] = self.nodes[b.source], self.nodes[b.target]

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict:
        """Counts used in reports: nodes, branches, ends, joints, cycles, components, length."""
        deg = self.degrees()
        return {
            "nodes": len(self.nodes),
            "branches": len(self.branches),
            "ends": sum(1 for d in deg.values() if d == 1),
            "joints": sum(1 for d in deg.values() if d >= 3),
            "monofurcations": sum(1 for d in deg.values() if d == 2),
            "cycles": self.cycle_count(),
            "components": len([c for c in self.components() if c[1]]),
            "total_length_mm": round(self.total_length(), 4),
        }

    def __repr__(self) -> str:
        s = self.summary()
        return (f"VascularGraph({s['nodes']} nodes, {s['branches']} branches, "
                f"{s['cycles']} cycles, {s['components']} components)")
