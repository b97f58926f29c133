"""Automatic flow direction of a vascular graph (the paper's hand work, §3.1).

Every component gets one root: by default its free end (degree-1 node) with the
largest end radius (an inlet is the widest vessel of a tree), or, for the component
whose centerline passes nearest to a given point, its node nearest to that point (a
point a few radii away from every centerline is refused: see :func:`choose_roots`).
Each branch is then directed from its end that is nearer to the root, along the graph
(shortest path, lengths in mm), to the farther one; ties are broken by node id.
Because every node's shortest-path predecessor points to it,

* the result has no directed cycle, even through loops (a loop's two sides meet at
  a joint with two parents);
* every node is reachable from its component's root, and the root is the only node
  without an incoming branch.

:func:`reverse_branches` then flips named branches by id (the CLI's ``--reverse``).
"""

from __future__ import annotations

import numpy as np

from .errors import GraphError, InputError
from .graph import VascularGraph

__all__ = ["orient_graph", "reverse_branches", "choose_roots"]


def _end_radius(g: VascularGraph) -> dict[int, float]:
    r = {}
    for b in g.branches.values():
        r[b.source] = max(r.get(b.source, 0.0), float(b.radii[0]))
        r[b.target] = max(r.get(b.target, 0.0), float(b.radii[-1]))
    return r


#: A root point is accepted within ``max(ROOT_REACH_RADII * r, ROOT_REACH_MIN_MM)`` of the
#: nearest centerline point, ``r`` the graph's largest radius. A point in the lumen is
#: within a radius; one clicked on the wall or just past an open end (where the centerline
#: of a wide vessel can stop a radius or more short of the opening, and the nearest
#: centerline point may be a thinner branch's) within ~2 r, so 3 r leaves a margin, and
#: 5 mm keeps one for thin vessels (a few voxels, a click's precision). A point farther away
#: is not on this vessel tree: usually coordinates of another convention.
ROOT_REACH_RADII = 3.0
ROOT_REACH_MIN_MM = 5.0


def _nearest_centerline(g: VascularGraph, p: np.ndarray):
    """(distance mm, branch id) of the centerline point nearest to ``p``."""
    best = (np.inf, None)
    for b in g.branches.values():
        d = float(np.linalg.norm(b.points - p, axis=1).min())
        if d < best[0]:
            best = (d, b.id)
    return best


def choose_roots(g: VascularGraph, root_point=None) -> dict[int, int]:
    """Root node of every component: ``{component index: node id}``.

    With ``root_point`` ((3,) mm, ITK/LPS), the component whose centerline passes
    nearest to the point is rooted at its node nearest to the point; the other
    components use the default rule. A point farther than
    ``max(ROOT_REACH_RADII * r, ROOT_REACH_MIN_MM)`` from every centerline (``r``: the
    graph's largest radius) raises :class:`InputError`, which says when
    ``(-x, -y, z)`` (the point read as RAS, e.g. from 3D Slicer) would be accepted.
    """
    deg = g.degrees()
    er = _end_radius(g)
    comps = [c for c in g.components() if c[1]]
    roots = {}
    forced = None
    if root_point is not None:
        p = np.asarray(root_point, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InputError(f"root={p.tolist()}: expected three finite coordinates x,y,z in mm")
        if not g.branches:
            raise InputError("root: the graph has no branch to root")
        gap, bid = _nearest_centerline(g, p)
        r = max(float(b.radii.max()) for b in g.branches.values())
        reach = max(ROOT_REACH_RADII * r, ROOT_REACH_MIN_MM)
        if gap > reach:
            pt = ",".join(f"{v:g}" for v in p)
            msg = (f"root={pt}: the point is {gap:.4g} mm from the nearest vessel centerline (at most "
                   f"{reach:.3g} mm expected: {ROOT_REACH_RADII:g} times the largest radius, {r:.3g} mm, at "
                   f"least {ROOT_REACH_MIN_MM:g} mm; coordinates are ITK/LPS mm)")
            q = p * np.array([-1.0, -1.0, 1.0])
            gap_q, _bid = _nearest_centerline(g, q)
            if gap_q <= reach:
                msg += (f"; it looks like RAS coordinates (3D Slicer): the LPS point is {gap_q:.3g} mm from "
                        f"a vessel, --root={','.join(f'{v:g}' for v in q)}")
            raise InputError(msg)
        comp = next(nodes for nodes, br in comps if bid in br)
        ids = list(comp)
        d = np.linalg.norm(np.array([g.nodes[n] for n in ids]) - p, axis=1)
        forced = ids[int(np.argmin(d))]
    for k, (nodes, _br) in enumerate(comps):
        if forced is not None and forced in nodes:
            roots[k] = forced
            continue
        ends = [n for n in nodes if deg.get(n, 0) == 1]
        pool = ends or nodes
        roots[k] = max(pool, key=lambda n: (er.get(n, 0.0), -n))
    return roots


def orient_graph(graph: VascularGraph, *, root_point=None) -> tuple[VascularGraph, dict]:
    """Direct every branch away from its component's root (returns a new graph).

    Parameters
    ----------
    graph : VascularGraph
    root_point : (3,) float, mm, optional
        Root the component whose centerline passes nearest at its node nearest to the
        point; :class:`InputError` when the point is far from every centerline
        (see :func:`choose_roots`).

    Returns
    -------
    graph : VascularGraph
        Copy with branches (points, radii) reversed where needed; ``attrs["roots"]``
        lists the root node ids.
    report : dict
        ``roots`` (id and position), ``flipped`` (branch ids reversed), ``multi_parent_joints``.
    """
    g = graph.copy()
    if not g.branches:
        raise GraphError("the graph has no branches to orient")
    roots = choose_roots(g, root_point)
    dist, _ = g.shortest_paths(list(roots.values()))
    flipped = []
    for bid, b in list(g.branches.items()):
        if b.source == b.target:
            continue
        ks = (dist.get(b.source, np.inf), b.source)
        kt = (dist.get(b.target, np.inf), b.target)
        if kt < ks:
            g.branches[bid] = b.reversed()
            flipped.append(bid)
    indeg = {n: 0 for n in g.nodes}
    for b in g.branches.values():
        indeg[b.target] = indeg.get(b.target, 0) + 1
    multi = sorted(n for n, k in indeg.items() if k >= 2)
    g.attrs["roots"] = sorted(roots.values())
    report = {
        "roots": [{"node": int(r), "position_mm": [round(float(v), 4) for v in g.nodes[r]]}
                  for r in sorted(roots.values())],
        "root_rule": "given point" if root_point is not None else "free end of largest radius",
        "flipped": sorted(int(b) for b in flipped),
        "multi_parent_joints": [int(n) for n in multi],
    }
    return g, report


def reverse_branches(graph: VascularGraph, branch_ids) -> VascularGraph:
    """Copy of ``graph`` with the named branches reversed; unknown ids raise :class:`InputError`."""
    g = graph.copy()
    ids = [int(b) for b in branch_ids]
    missing = [b for b in ids if b not in g.branches]
    if missing:
        raise InputError(f"--reverse {','.join(str(b) for b in ids)}: branch id(s) {missing} do not exist "
                         f"(branches are {sorted(g.branches)[:20]}{'...' if len(g.branches) > 20 else ''})")
    for b in ids:
        g.reverse_branch(b)
    return g
