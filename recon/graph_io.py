"""Reading and writing vascular graphs: ``graph.json``, SWC and VMTK centerline ``.vtp``.

Every reader returns a validated :class:`~recon.graph.VascularGraph` in millimetres.
Unit-less formats (SWC, VTP) take ``units`` (``um``, ``mm``, ``cm``, ``m``) that
say what their numbers are; JSON files carry their own ``"units"`` field.

graph.json layout::

    {"units": "mm",
     "nodes": [{"id": 0, "position": [x, y, z]}, ...],
     "branches": [{"id": 0, "source": 0, "target": 1,
                   "points": [[x, y, z], ...], "radii": [r, ...], ...extra fields}],
     ...extra top-level fields}
"""

from __future__ import annotations

import json
import numbers
import os
from pathlib import Path

import numpy as np

from .errors import GraphError, InputError
from .graph import VascularGraph
from .units import to_mm_factor

__all__ = ["read_graph", "write_graph", "read_graph_json", "write_graph_json", "read_swc",
           "write_swc", "read_swc_samples", "read_vtp_centerlines", "segments_to_graph", "graph_to_dict", "graph_from_dict"]


# --------------------------------------------------------------------------- JSON
def graph_to_dict(graph: VascularGraph) -> dict:
    """The graph.json content as a plain dict (mm)."""
    d = {"units": "mm", **{k: v for k, v in graph.attrs.items() if k not in ("nodes", "branches")}}
    d["nodes"] = [{"id": int(n), "position": [float(v) for v in p]} for n, p in sorted(graph.nodes.items())]
    d["branches"] = []
    for b in sorted(graph.branches.values(), key=lambda b: b.id):
        d["branches"].append({
            "id": int(b.id), "source": int(b.source), "target": int(b.target),
            "points": np.round(b.points, 6).tolist(), "radii": np.round(b.radii, 6).tolist(),
            **b.attrs})
    return d


def graph_from_dict(d: dict, *, source: str = "graph") -> VascularGraph:
    """Build and validate a graph from graph.json content."""
    if not isinstance(d, dict) or not isinstance(d.get("branches"), list):
        raise GraphError(f"{source}: not a graph.json (no 'branches' list)")
    if not isinstance(d.get("nodes", []), list):
        raise GraphError(f"{source}: malformed graph.json ('nodes' is not a list)")
    try:
        scale = to_mm_factor(d.get("units", "mm"))
    except InputError as e:
        raise GraphError(f"{source}: {e}") from None
    g = VascularGraph()
    g.attrs = {k: v for k, v in d.items() if k not in ("units", "nodes", "branches")}

    def _id(v, what):
        # ids are integers: 0.2 and 0.7 would both become node 0 (and True would be 1)
        if v is None and what == "branch id":
            return None
        if isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) or \
                isinstance(v, float) and v.is_integer():
            if -2**63 <= int(v) < 2**63:
                return int(v)
        raise GraphError(f"{source}: malformed graph.json ({what} {v!r} is not a 64-bit integer)")

    try:
        for n in d.get("nodes", []):
            g.add_node(np.asarray(n["position"], dtype=float) * scale, _id(n["id"], "node id"))
        for b in d["branches"]:
            extra = {k: v for k, v in b.items() if k not in ("id", "source", "target", "points", "radii")}
            g.add_branch(_id(b["source"], "branch source"), _id(b["target"], "branch target"),
                         np.asarray(b["points"], dtype=float) * scale, np.asarray(b["radii"], dtype=float) * scale,
                         _id(b.get("id"), "branch id"), **extra)
    except (KeyError, TypeError, ValueError, AttributeError) as e:     # (AttributeError: a branch not an object)
        if isinstance(e, GraphError):
            raise
        raise GraphError(f"{source}: malformed graph.json ({type(e).__name__}: {e})") from None
    if not d.get("nodes"):  # nodes may be implied by branch ends
        for b in g.branches.values():
            for nid, p in ((b.source, b.points[0]), (b.target, b.points[-1])):
                if nid not in g.nodes:
                    g.add_node(p, nid)
    return g.validate()


def read_graph_json(path) -> VascularGraph:
    try:
        with open(path, encoding=_text_encoding(path)) as f:
            d = json.load(f)
    except json.JSONDecodeError as e:
        raise GraphError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
    return graph_from_dict(d, source=str(path))


def write_graph_json(graph: VascularGraph, path) -> None:
    _atomic_write_text(path, json.dumps(graph_to_dict(graph), indent=1))


# --------------------------------------------------------------------------- SWC
def _int_field(text: str) -> int:
    """An SWC integer column: exact for long ids ("100000000000000001"), "3.0" accepted."""
    try:
        return int(text)
    except ValueError:
        return int(float(text))


def _swc_rows(path):
    """The checked samples of an SWC file: ``rows`` (tuples ``id, type, x, y, z, radius, parent`` in
    the file's unit), ``ids`` (id -> row index) and ``children`` (id -> child ids), refusing
    non-numeric, non-finite or non-positive values, repeated ids, missing parents and parent cycles."""
    rows = []
    with open(path, encoding=_text_encoding(path), errors="replace") as f:
        for ln, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split()
            if len(parts) < 7:
                raise GraphError(f"{path}:{ln}: SWC line needs 7 columns (id type x y z radius parent), got {len(parts)}")
            try:
                rows.append((_int_field(parts[0]), _int_field(parts[1]), float(parts[2]), float(parts[3]),
                             float(parts[4]), float(parts[5]), _int_field(parts[6])))
            except (ValueError, OverflowError):
                raise GraphError(f"{path}:{ln}: SWC line has a non-numeric column: {line!r}") from None
            if not all(-2**63 <= v < 2**63 for v in (rows[-1][0], rows[-1][6])):
                raise GraphError(f"{path}:{ln}: SWC sample id or parent id beyond 64-bit integers: {line!r}")
            if not np.all(np.isfinite(rows[-1][2:6])):
                raise GraphError(f"{path}:{ln}: SWC sample {rows[-1][0]} has a NaN or infinite coordinate or radius")
            if not rows[-1][5] > 0:
                raise GraphError(f"{path}:{ln}: SWC sample {rows[-1][0]} has radius {rows[-1][5]:g}, "
                                 "which is not positive")
    if not rows:
        raise GraphError(f"{path}: SWC file has no samples")
    ids = {r[0]: i for i, r in enumerate(rows)}
    if len(ids) != len(rows):
        raise GraphError(f"{path}: SWC sample ids are not unique")
    children: dict[int, list[int]] = {r[0]: [] for r in rows}
    for r in rows:
        if r[6] != -1:
            if r[6] not in ids:
                raise GraphError(f"{path}: SWC sample {r[0]} has parent {r[6]}, which does not exist")
            children[r[6]].append(r[0])
    # samples whose parent chain never reaches a root (parent links in a cycle) would be
    # dropped without a word: refuse them
    seen = set()
    stack = [r[0] for r in rows if r[6] == -1]
    while stack:
        sid = stack.pop()
        if sid not in seen:
            seen.add(sid)
            stack.extend(children[sid])
    if len(seen) != len(rows):
        cyc = sorted(sid for sid in ids if sid not in seen)
        raise GraphError(f"{path}: {len(cyc)} SWC sample(s) have parent links in a cycle that never reaches a root "
                         f"(parent -1), e.g. ids {cyc[:5]}")
    return rows, ids, children


def read_swc_samples(path, *, units: str = "mm") -> dict:
    """The raw samples of an SWC file, in mm, without building a graph (the true lumen of a
    traced tree is the union of round cones between each sample and its parent).

    Returns
    -------
    dict with ``id`` (n,) int64, ``type`` (n,) int64, ``xyz`` (n, 3) float64 mm,
    ``radius`` (n,) float64 mm, ``parent`` (n,) int64 row index of the parent (-1 for a root).
    The same checks as :func:`read_swc` apply (one-line :class:`GraphError`)."""
    scale = to_mm_factor(units)
    rows, ids, _ = _swc_rows(path)
    a = np.array([r[2:6] for r in rows], dtype=np.float64) * scale
    return {"id": np.array([r[0] for r in rows], dtype=np.int64),
            "type": np.array([r[1] for r in rows], dtype=np.int64),
            "xyz": a[:, :3], "radius": a[:, 3],
            "parent": np.array([ids[r[6]] if r[6] != -1 else -1 for r in rows], dtype=np.int64)}


def read_swc(path, *, units: str = "mm") -> VascularGraph:
    """Read an SWC file (``id type x y z radius parent``) as a directed graph.

    Samples with parent -1 are roots; samples whose child count is not 1 (and
    roots) become graph nodes, the chains between them branches. Duplicate
    consecutive samples are merged, and a branch of coincident samples only (a child traced
    on its parent, also at a junction) is contracted, by :meth:`VascularGraph.validate`.
    """
    scale = to_mm_factor(units)
    rows, ids, children = _swc_rows(path)
    pos = {r[0]: np.array(r[2:5]) * scale for r in rows}
    rad = {r[0]: r[5] * scale for r in rows}
    typ = {r[0]: r[1] for r in rows}
    is_node = {r[0]: (r[6] == -1) or len(children[r[0]]) != 1 for r in rows}
    g = VascularGraph()
    for sid in ids:
        if is_node[sid]:
            g.add_node(pos[sid], sid)
    for sid in ids:
        if not is_node[sid]:
            continue
        for c in children[sid]:
            chain = [sid, c]
            while not is_node[chain[-1]]:
                chain.append(children[chain[-1]][0])
            g.add_branch(sid, chain[-1], [pos[s] for s in chain], [rad[s] for s in chain],
                         swc_type=int(typ[chain[1]]))
    lonely = [n for n in g.nodes if not children[n] and rows[ids[n]][6] == -1]
    if len(lonely) == len(g.nodes):
        raise GraphError(f"{path}: SWC file has no connected samples (every sample is a root)")
    return g.validate()


def write_swc(graph: VascularGraph, path, *, units: str = "mm") -> None:
    """Write the graph as SWC. Each branch's interior samples get their own ids.

    A node with several parents (or a loop) cannot be said in SWC's tree form: the
    extra parents' branches are written as separate chains whose last sample
    duplicates the node (a reader gets the same geometry, not the joint).
    """
    scale = 1.0 / to_mm_factor(units)
    lines = ["# id type x y z radius parent  (written by vascsim)"]
    sid: dict[int, int] = {}
    nxt = 1
    # walk from roots so parents precede children
    order = _bfs_branches(graph)
    node_radius = {}
    for b in graph.branches.values():
        node_radius.setdefault(b.source, b.radii[0])
        node_radius.setdefault(b.target, b.radii[-1])

    def emit(p, r, parent, t=3):
        nonlocal nxt
        lines.append(f"{nxt} {t} {p[0]*scale:.6f} {p[1]*scale:.6f} {p[2]*scale:.6f} {r*scale:.6f} {parent}")
        nxt += 1
        return nxt - 1

    for bid in order:
        b = graph.branches[bid]
        t = int(b.attrs.get("swc_type", 3))
        if b.source not in sid:
            sid[b.source] = emit(b.points[0], b.radii[0], -1, t)
        parent = sid[b.source]
        for p, r in zip(b.points[1:-1], b.radii[1:-1]):
            parent = emit(p, r, parent, t)
        if b.target not in sid:
            sid[b.target] = emit(b.points[-1], b.radii[-1], parent, t)
        else:
            emit(b.points[-1], b.radii[-1], parent, t)
    _atomic_write_text(path, "\n".join(lines) + "\n")


def _bfs_branches(graph: VascularGraph) -> list[int]:
    order, seen_nodes, seen = [], set(), set()
    starts = graph.roots() + sorted(graph.nodes)
    for s in starts:
        if s in seen_nodes:
            continue
        queue = [s]
        seen_nodes.add(s)
        while queue:
            n = queue.pop(0)
            for bid in sorted(graph.out_branches(n)):
                if bid in seen:
                    continue
                seen.add(bid)
                order.append(bid)
                t = graph.branches[bid].target
                if t not in seen_nodes:
                    seen_nodes.add(t)
                    queue.append(t)
    order += [b for b in sorted(graph.branches) if b not in seen]
    return order


# --------------------------------------------------------------------------- VTP
def read_vtp_centerlines(path, *, units: str = "mm", radius_array: str = "MaximumInscribedSphereRadius",
                         merge_tol: float = 0.5) -> VascularGraph:
    """Read VMTK centerlines (``.vtp`` polylines with a radius point array).

    VMTK writes one polyline per inlet-to-outlet path, so shared trunks appear
    several times. They are merged: each polyline after the first follows the
    graph built so far while it stays within ``merge_tol`` times the local radius
    of it, and leaves it at a new joint. The result keeps the polyline direction
    (inlet first) as the flow direction.

    A file of short cells that share their points (SimVascular / the Vascular Model
    Repository write one two-point line per segment, with ``GlobalNodeId``) is a graph
    already: its cells are chained through the points they share, a point used by one cell
    or by three or more being a node (:func:`segments_to_graph`).
    """
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    scale = to_mm_factor(units)
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    if os.path.getsize(path) == 0:
        raise GraphError(f"{path}: empty file (expected VTK XML polydata centerlines)")
    from vtkmodules.vtkCommonCore import vtkObject

    reader = vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    # VTK prints a malformed file's parser errors (a dozen lines) on stderr: the error below says it
    shown = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        reader.Update()
    finally:
        vtkObject.SetGlobalWarningDisplay(shown)
    poly = reader.GetOutput()
    if poly is None or poly.GetNumberOfPoints() == 0:
        raise GraphError(f"{path}: not a readable VTK polydata file with points")
    pts = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64) * scale
    arr = poly.GetPointData().GetArray(radius_array)
    if arr is None:
        names = [poly.GetPointData().GetArrayName(i) for i in range(poly.GetPointData().GetNumberOfArrays())]
        raise GraphError(f"{path}: no point array {radius_array!r} (arrays: {names})")
    rad = vtk_to_numpy(arr).astype(np.float64).reshape(-1) * scale
    lines = poly.GetLines()
    conn = vtk_to_numpy(lines.GetConnectivityArray()) if lines.GetNumberOfCells() else np.zeros(0, int)
    offs = vtk_to_numpy(lines.GetOffsetsArray()) if lines.GetNumberOfCells() else np.zeros(1, int)
    polylines = [conn[offs[i]:offs[i + 1]] for i in range(len(offs) - 1)]
    polylines = [p for p in polylines if len(p) >= 2]
    if not polylines:
        raise GraphError(f"{path}: no polylines")
    if np.median([len(p) for p in polylines]) <= 2 and len(polylines) > 1:
        # one cell per segment: the shared point ids (or coincident points) are the topology
        upts, first, ids = np.unique(pts, axis=0, return_index=True, return_inverse=True)
        ids = ids.reshape(-1)
        if np.bincount(np.concatenate([ids[p] for p in polylines])).max() > 1:
            return segments_to_graph(upts, rad[first], [ids[p] for p in polylines], source=str(path))
    return merge_polylines([(pts[p], rad[p]) for p in polylines], merge_tol=merge_tol)


def segments_to_graph(points, radii, cells, *, source: str = "segments") -> VascularGraph:
    """A graph from cells (point-id sequences) that share their points.

    Parameters
    ----------
    points : (n, 3) float64, mm
    radii : (n,) float64, mm
    cells : list of (m,) int
        Point ids of each cell (a segment or a polyline), in the written direction.
    source : str
        Named in errors.

    Returns
    -------
    VascularGraph
        A node at each point that is not shared by exactly two cell edges (ends, joints),
        a branch per chain between nodes (a closed chain of its own gets one node). Each branch
        runs the way most of its edges were written (VMTK writes inlet to outlet).
    """
    points = np.asarray(points, np.float64)
    radii = np.asarray(radii, np.float64)
    edges = np.concatenate([np.stack([c[:-1], c[1:]], axis=1) for c in cells if len(c) >= 2])
    edges = edges[edges[:, 0] != edges[:, 1]]
    if not len(edges):
        raise GraphError(f"{source}: no segment of two distinct points")
    # drop repeated edges (a segment written twice)
    key = np.sort(edges, axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    edges = edges[np.sort(first)]
    nbr: dict[int, list[tuple[int, int]]] = {}
    for e, (a, b) in enumerate(edges):
        nbr.setdefault(int(a), []).append((int(b), e))
        nbr.setdefault(int(b), []).append((int(a), e))
    used = np.zeros(len(edges), bool)
    g = VascularGraph()
    node_of: dict[int, int] = {}

    def node(pid):
        if pid not in node_of:
            node_of[pid] = g.add_node(points[pid])
        return node_of[pid]

    def walk(start, e0, nxt):
        chain, fwd = [start], 0
        cur, e = start, e0
        while True:
            used[e] = True
            fwd += 1 if int(edges[e, 0]) == cur else -1
            cur = nxt
            chain.append(cur)
            if len(nbr[cur]) != 2 or cur == start:
                return chain, fwd
            (n1, e1), (n2, e2) = nbr[cur]
            nxt, e = (n1, e1) if not used[e1] else (n2, e2)
            if used[e]:
                return chain, fwd

    def add(chain, fwd):
        chain = chain if fwd >= 0 else chain[::-1]
        ids = np.asarray(chain)
        if len(np.unique(ids)) < 2:
            return
        g.add_branch(node(chain[0]), node(chain[-1]), points[ids], radii[ids])

    for pid in sorted(nbr):                       # chains from the nodes (ends, joints)
        if len(nbr[pid]) == 2:
            continue
        for q, e in nbr[pid]:
            if not used[e]:
                add(*walk(pid, e, q))
    for e in np.nonzero(~used)[0]:                # closed chains with no node
        if not used[e]:
            a, b = int(edges[e, 0]), int(edges[e, 1])
            add(*walk(a, int(e), b))
    return g.validate()


def merge_polylines(polylines, *, merge_tol: float = 0.5) -> VascularGraph:
    """Merge overlapping inlet-to-outlet paths into one graph with real joints.

    ``polylines`` is a list of ``(points (n,3) mm, radii (n,) mm)``. The paths are first
    turned to start where most of them meet (VMTK writes every path from its source seed:
    a file written outlet first, or with some paths reversed, still has its inlet as the
    root). A point of a later path is "shared" while its distance to the graph so far is
    below ``merge_tol * radius``; each maximal run of unshared points becomes a branch from
    the joint where it leaves the graph (or the path's start) to the joint where it rejoins
    it (or the path's end). A run between two shared stretches (a loop) is kept unless it
    strays for less than 4 radii (noise); a path shared nowhere is a new tree.
    """
    from scipy.spatial import cKDTree

    g = VascularGraph()
    for p, r in _common_start(polylines, merge_tol):
        if not g.branches:
            g.add_branch(g.add_node(p[0]), g.add_node(p[-1]), p, r)
            continue
        tree = cKDTree(np.concatenate([b.points for b in g.branches.values()]))
        dist, idx = tree.query(p)
        ref_r = np.concatenate([b.radii for b in g.branches.values()])[idx]
        shared = dist <= merge_tol * np.maximum(ref_r, r)
        # maximal runs [lo, hi] of unshared points
        edges = np.diff(np.r_[0, (~shared).astype(np.int8), 0])
        for lo, hi in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1):
            starts_shared, ends_shared = lo > 0, hi < len(p) - 1
            if starts_shared and ends_shared:
                # leaves and rejoins: a loop, unless it strays from the graph for a few radii only
                seg = p[lo - 1:hi + 2]
                if np.linalg.norm(np.diff(seg, axis=0), axis=1).sum() < 4.0 * float(r[lo - 1:hi + 2].max()):
                    continue
            pts, rad = p[lo:hi + 1], r[lo:hi + 1]
            a = _joint_at(g, p[lo - 1]) if starts_shared else g.add_node(p[0])
            b = _joint_at(g, p[hi + 1]) if ends_shared else g.add_node(p[-1])
            if starts_shared:
                pts, rad = np.vstack([g.nodes[a], pts]), np.concatenate([[r[lo - 1]], rad])
            if ends_shared:
                pts, rad = np.vstack([pts, g.nodes[b]]), np.concatenate([rad, [r[hi + 1]]])
            g.add_branch(a, b, pts, rad)
    return g.validate()


def _common_start(polylines, merge_tol):
    """The paths as float arrays, turned (reversed) to start at their common source where they
    are inlet-to-outlet paths written in either direction: every path ends at one point and
    runs along another path from there for at least 4 radii. A file already in order, or one of
    branch pieces that only touch at their ends (vmtkbranchextractor), is left as it is."""
    from scipy.spatial import cKDTree

    paths = [(np.asarray(p, float), np.asarray(r, float)) for p, r in polylines]
    n = len(paths)
    if n < 2:
        return paths
    ends = np.array([[p[0], p[-1]] for p, _ in paths])                 # (n, 2, 3)
    rads = np.array([[r[0], r[-1]] for _, r in paths])
    near_c = None
    for k in range(n):                 # a point that is an end of every path (the first path's)
        for side in (0, 1):
            near = np.linalg.norm(ends - ends[k, side], axis=2) <= merge_tol * np.maximum(rads, rads[k, side])
            if near.any(axis=1).all() and not near[:, 0].all():
                near_c = near
                break
        if near_c is not None:
            break
    if near_c is None:
        return paths                   # all start at one point already, or no common end
    turned = [(p[::-1], r[::-1]) if near_c[i, 1] and not near_c[i, 0] else (p, r)
              for i, (p, r) in enumerate(paths)]
    # inlet-to-outlet paths overlap from their source on; branch pieces part at once (the first
    # few paths tell: each check builds a tree of the others' points)
    for i, (p, r) in enumerate(turned[:8]):
        others = np.concatenate([q for j, (q, _) in enumerate(turned) if j != i])
        rr = np.concatenate([q for j, (_, q) in enumerate(turned) if j != i])
        d, idx = cKDTree(others).query(p)
        shared = d <= merge_tol * np.maximum(rr[idx], r)
        k = int(np.argmin(shared)) if not shared.all() else len(p) - 1
        if np.linalg.norm(np.diff(p[:k + 1], axis=0), axis=1).sum() < 4.0 * float(r[0]):
            return paths
    return turned


def _joint_at(g: VascularGraph, q) -> int:
    """The node at the graph point nearest ``q``: a branch end's node, or a new node that splits
    the branch there."""
    best = None
    for b in g.branches.values():
        d = np.linalg.norm(b.points - q, axis=1)
        i = int(np.argmin(d))
        if best is None or d[i] < best[0]:
            best = (d[i], b.id, i)
    _, bid, bi = best
    br = g.branches[bid]
    if bi == 0:
        return br.source
    if bi == len(br.points) - 1:
        return br.target
    joint = g.add_node(br.points[bi])
    g.add_branch(joint, br.target, br.points[bi:], br.radii[bi:])
    br.points, br.radii, br.target = br.points[:bi + 1], br.radii[:bi + 1], joint
    return joint


# --------------------------------------------------------------------------- dispatch
#: The graph file formats :func:`read_graph` reads (:func:`write_graph`: ``.json``, ``.swc``).
GRAPH_SUFFIXES = (".json", ".swc", ".vtp")


def read_graph(path, *, units: str = "mm") -> VascularGraph:
    """Read a graph from ``.json``, ``.swc`` or ``.vtp`` (by extension)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, expected a graph file (.json, .swc, .vtp)")
    ext = path.suffix.lower()
    try:
        if ext == ".json":
            return read_graph_json(path)
        if ext == ".swc":
            return read_swc(path, units=units)
        if ext == ".vtp":
            return read_vtp_centerlines(path, units=units)
    except UnicodeDecodeError:
        raise GraphError(f"{path}: not a text file") from None
    except GraphError as e:     # the graph's own checks (a branch's NaN, a bad radius): name the file
        if str(path) in str(e):
            raise
        raise GraphError(f"{path}: {e}") from None
    raise InputError(f"{path}: unknown graph format {ext!r}; expected .json, .swc or .vtp")


def write_graph(graph: VascularGraph, path, *, units: str = "mm") -> None:
    """Write ``.json`` or ``.swc`` by extension."""
    ext = Path(path).suffix.lower()
    if ext == ".json":
        write_graph_json(graph, path)
    elif ext == ".swc":
        write_swc(graph, path, units=units)
    else:
        raise InputError(f"{path}: cannot write graph format {ext!r}; expected .json or .swc")


def _text_encoding(path) -> str:
    """UTF-8, without the byte-order mark Windows editors put first, or UTF-16 where its mark says so."""
    with open(path, "rb") as f:
        head = f.read(2)
    return "utf-16" if head in (b"\xff\xfe", b"\xfe\xff") else "utf-8-sig"


def _atomic_write_text(path, text: str) -> None:
    from ._files import atomic_write_text

    atomic_write_text(path, text)
