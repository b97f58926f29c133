"""Graph to smooth surface (paper §2.2): base mesh, Catmull-Clark levels, checks, outputs.

>>> surface = mesh_graph(graph, levels=2)          # doctest: +SKIP
>>> surface.levels[0]   # L0 quad base mesh (square cross-sections)
>>> surface.levels[2]   # L2: 16-gon cross-sections, = S2 @ S1 @ L0.vertices
"""

from __future__ import annotations

import json
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ._params import check_param_types, params_from_dict  # noqa: F401 (check_param_types: reconstruct)
from .errors import InputError, MeshError
from .graph import VascularGraph
from .sections import SectionParams
from .tiling import TilingParams, tile_graph

__all__ = ["MeshParams", "FitParams", "VesselSurface", "mesh_graph", "write_mesh_outputs", "mesh_report_level"]


@dataclass(frozen=True)
class FitParams:
    """Fitting the subdivided surface to the traced lumen (the union of round cones between
    consecutive samples of each branch, :mod:`recon.lumen`).

    The tiled base mesh is a design: square sections on a smoothed centreline, convex joint
    patches. Its vertices are then chosen so that the final level best fits the lumen, in the
    least-squares sense: ``min |W^(1/2) (S V - P)|^2 + lambda |V - V_tiled|^2`` with ``S`` the
    product of the Catmull-Clark operators, ``P`` the nearest lumen points of the current final
    vertices (each vertex against the cones of its own branch, or of its joint's branches, so a
    vessel is never pulled onto its neighbour) and ``lambda`` = ``weight`` times the mean
    diagonal of ``S^T S``. The topology (and so every check) is that of the tiling.

    enabled : fit at all.
    weight : pull toward the tiled base mesh (smoothness; 0 = none). On BraVa BG05 (to the
        lumen RMS / kappa1 RMS of L1 tube walls): no fit 0.114 mm / 0.349, weight 0.1
        0.090 / 0.503, 0.5 0.094 / 0.425, 2.0 0.099 / 0.380: the lumen's creases and radius
        jumps roughen what follows them closely.
    iterations : fits, each from the nearest points of the previous one.
    max_move_radii : a target farther than this many local radii from its vertex is not used
        (a vertex far from its own vessel's lumen is the tiling's, not the lumen's, business).
    max_rows_per_vertex : at most this many final-level vertices per base vertex enter the fit
        (a regular subset; they are many more than the unknowns either way).
    """

    enabled: bool = True
    weight: float = 0.5
    iterations: int = 1
    max_move_radii: float = 1.0
    max_rows_per_vertex: int = 4


@dataclass(frozen=True)
class MeshParams:
    """All parameters of graph-to-surface meshing (defaults: see :class:`TilingParams`,
    :class:`FitParams`)."""

    tiling: TilingParams = field(default_factory=TilingParams)
    fit: FitParams = field(default_factory=FitParams)

    @classmethod
    def from_dict(cls, d: dict) -> "MeshParams":
        """From ``{"sections": {...}, "tiling": {...}, "fit": {...}}`` (e.g. a TOML table);
        unknown keys raise."""
        d = dict(d or {})
        sec = _dc_from(SectionParams, d.pop("sections", {}), "mesh.sections")
        til = d.pop("tiling", {})
        if not isinstance(til, dict):
            raise InputError(f"[mesh.tiling] parameters: expected a table of parameters, got {til!r}")
        fit = _dc_from(FitParams, d.pop("fit", {}), "mesh.fit")
        if d:
            raise InputError(f"[mesh] parameters: unknown keys {sorted(d)}; expected 'sections', 'tiling', 'fit'")
        return cls(tiling=_dc_from(TilingParams, {**til, "sections": sec}, "mesh.tiling"), fit=fit)

    @classmethod
    def from_toml(cls, path) -> "MeshParams":
        try:
            with open(path, "rb") as f:
                d = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise InputError(f"{path}: cannot read mesh parameters ({e})") from None
        return cls.from_dict(d.get("mesh", d))

    def to_dict(self) -> dict:
        return asdict(self)


def _dc_from(cls, d, name):
    return params_from_dict(cls, d, name, skip=("sections",))


def _short_list(v, n: int = 8) -> str:
    """``[a, b, ...]`` cut after ``n`` items, with the count when cut (one-line messages)."""
    v = list(v)
    if len(v) <= n:
        return str(v)
    return "[" + ", ".join(str(x) for x in v[:n]) + f", ... ({len(v)} in all)]"


@dataclass
class VesselSurface:
    """The smooth vessel surface of a graph.

    levels : list of :class:`recon.polymesh.PolyMesh`, mm; ``levels[0]`` is the L0
        base mesh, ``levels[k]`` its k-th Catmull-Clark refinement.
    operators : list of scipy.sparse CSR; ``levels[k].vertices = operators[k-1] @ levels[k-1].vertices``.
    sections : dict branch id -> :class:`recon.sections.BranchSections`.
    report : dict (per level checks, seconds per stage, graph counts).
    """

    graph: VascularGraph
    levels: list
    operators: list
    sections: dict
    report: dict

    @property
    def base(self):
        return self.levels[0]

    @property
    def final(self):
        return self.levels[-1]


def mesh_report_level(mesh, *, self_intersection: bool = False) -> dict:
    """Checks of one level: counts, watertight, manifold, orientation, Euler characteristic, genus."""
    from .polymesh import check_mesh, self_intersections

    c = check_mesh(mesh)
    out = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items()}
    out["manifold"] = bool(c["edge_manifold"] and c["vertex_manifold"])
    g = c["genus"]
    out["genus_total"] = int(sum(g)) if isinstance(g, (list, tuple, np.ndarray)) else int(g)
    if self_intersection:
        out["self_intersections"] = int(self_intersections(mesh))
    return out


def mesh_graph(graph: VascularGraph, *, levels: int = 2, open_ends: bool = False,
               params: MeshParams = MeshParams(), check: bool = True) -> VesselSurface:
    """Mesh a vascular graph into a smooth surface.

    Parameters
    ----------
    graph : VascularGraph, mm (validated here).
    levels : number of Catmull-Clark refinements after the L0 base mesh (>= 0).
    open_ends : leave the rings at graph ends open (CFD inlets/outlets) instead of capping.
    params : :class:`MeshParams`.
    check : compute the topology checks of each level into ``report``.
    """
    from .subdivision import catmull_clark_operator

    if not isinstance(levels, (int, np.integer)) or levels < 0 or levels > 6:
        raise InputError(f"levels={levels!r}: expected an integer from 0 to 6")
    g = graph.copy().validate()
    # the tiling visits nodes and branches in dict order: canonical (id) order makes the surface
    # that of the same graph read back from graph.json (written sorted), whatever built it
    g.nodes = {n: g.nodes[n] for n in sorted(g.nodes)}
    g.branches = {b: g.branches[b] for b in sorted(g.branches)}
    t0 = time.perf_counter()
    bm = tile_graph(g, params=params.tiling, open_ends=open_ends)
    t_tile = time.perf_counter() - t0
    L0 = bm.to_polymesh()
    meshes, ops, t_sub = [L0], [], []
    for _ in range(levels):
        t1 = time.perf_counter()
        S, refined = catmull_clark_operator(meshes[-1])
        meshes.append(refined)
        ops.append(S)
        t_sub.append(time.perf_counter() - t1)
    t_fit = None
    if params.fit.enabled:
        t1 = time.perf_counter()
        fit_info = fit_to_lumen(g, meshes, ops, params.fit, fixed_boundary=open_ends)
        t_fit = time.perf_counter() - t1
    report = {
        "graph": g.summary(),
        "levels": levels,
        "open_ends": bool(open_ends),
        "params": params.to_dict(),
        "tiling": bm.info,
        "seconds": {"base_mesh": round(t_tile, 4), **{f"subdivide_L{k + 1}": round(t, 4)
                                                        for k, t in enumerate(t_sub)}},
    }
    if t_fit is not None:
        report["fit"] = fit_info
        report["seconds"]["fit_to_lumen"] = round(t_fit, 4)
    if check:
        t2 = time.perf_counter()
        report["per_level"] = {f"L{k}": mesh_report_level(m) for k, m in enumerate(meshes)}
        report["seconds"]["checks"] = round(time.perf_counter() - t2, 4)
        expect = sorted(_component_cycles(g))
        fin = report["per_level"][f"L{levels}"]
        got = sorted(fin["genus"]) if isinstance(fin["genus"], list) else [fin["genus"]]
        report["genus_expected"] = expect
        report["genus_matches_graph"] = got == expect
        ok = fin["edge_manifold"] and fin["vertex_manifold"] and fin["oriented"] and fin["outward"] and got == expect
        ok = ok and (fin["watertight"] or open_ends)
        report["ok"] = bool(ok)
        if not ok:
            raise MeshError(
                "the surface failed its checks: "
                + json.dumps({k: fin[k] for k in ("watertight", "edge_manifold", "vertex_manifold", "oriented", "outward")})
                + f", genus {_short_list(got)} (total {sum(got)}) vs graph cycles {_short_list(expect)} "
                f"(total {sum(expect)}) over {len(expect)} components")
    return VesselSurface(g, meshes, ops, bm.sections, report)


def _graph_cones(g: VascularGraph):
    """The round cones of every branch's consecutive samples and the branch of each."""
    from .lumen import RoundCones

    bs = list(g.branches.values())
    e = np.zeros((0, 3))
    cones = RoundCones(np.concatenate([b.points[:-1] for b in bs]), np.concatenate([b.points[1:] for b in bs]),
                       np.concatenate([b.radii[:-1] for b in bs]), np.concatenate([b.radii[1:] for b in bs]), e, e)
    return cones, np.concatenate([np.full(len(b.points) - 1, b.id, np.int64) for b in bs])


def _vertex_provenance(mesh):
    """(branch, node) of each vertex from its faces (-1 where none): a tube face's branch, a
    joint patch's node."""
    counts, idx = mesh.counts, mesh.indices
    face = np.repeat(np.arange(len(counts)), counts)
    vb = np.full(mesh.n_vertices, -1, np.int64)
    vn = np.full(mesh.n_vertices, -1, np.int64)
    fb, fn = mesh.face_branch[face], mesh.face_node[face]
    m = fb >= 0
    vb[idx[m]] = fb[m]
    m = fn >= 0
    vn[idx[m]] = fn[m]
    return vb, vn


def fit_to_lumen(g: VascularGraph, meshes: list, ops: list, params: FitParams, *,
                 fixed_boundary: bool = False) -> dict:
    """Refit the base mesh ``meshes[0]`` so that the final level fits the lumen of ``g`` (see
    :class:`FitParams`); every level is recomputed in place from the new base (``ops``), so
    ``levels[k].vertices == ops[k-1] @ levels[k-1].vertices`` still holds. With
    ``fixed_boundary`` the base mesh's boundary vertices (open ends) stay where they are.
    Returns a dict of counts and the RMS base-vertex move (mm)."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import splu

    from .lumen import nearest_cones

    V0 = meshes[0].vertices.copy()
    n0 = len(V0)
    S = sp.identity(n0, format="csr")
    for op in ops:
        S = (op @ S).tocsr()
    n = S.shape[0]
    step = max(1, int(np.ceil(n / max(params.max_rows_per_vertex * n0, 1))))
    rows = np.arange(0, n, step)
    Sr = S[rows]
    cones, cone_branch = _graph_cones(g)
    vb, vn = _vertex_provenance(meshes[-1])
    vb, vn = vb[rows], vn[rows]
    inc = g.incidence()
    nb = max(int(cone_branch.max()), 0) + 1
    joint_keys = np.unique(np.array([nid * nb + bid for nid, lst in inc.items() for bid, _ in lst], np.int64))

    def allowed(ii, jj):
        cb = cone_branch[jj]
        ok = (cb == vb[ii]) | ((vb[ii] < 0) & (vn[ii] < 0))
        at = vn[ii] >= 0
        if np.any(at):
            key = vn[ii][at] * nb + cb[at]
            ok[at] |= np.isin(key, joint_keys)
        return ok

    StS = (Sr.T @ Sr).tocsc()
    lam = params.weight * float(StS.diagonal().mean())
    reg = np.full(n0, lam)
    if fixed_boundary:
        # boundary vertices (open ends): those on an edge of one face only
        counts, idx = meshes[0].counts, meshes[0].indices
        st = np.repeat(np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
        pos = np.arange(len(idx))
        nxt = idx[st + (pos - st + 1) % np.repeat(counts, counts)]
        key, cnt = np.unique(np.minimum(idx, nxt) * n0 + np.maximum(idx, nxt), return_counts=True)
        one = key[cnt == 1]
        reg[np.unique(np.concatenate([one // n0, one % n0]))] = 1e6 * max(lam, 1.0)
    A = (StS + sp.diags(np.maximum(reg, 1e-12 * max(lam, 1e-12)))).tocsc()
    V = V0.copy()
    used = 0
    lu = splu(A)
    for _ in range(params.iterations):
        X = Sr @ V
        d, grad, cone = nearest_cones(X, cones, allowed=allowed)
        rloc = np.maximum(cones.r0, cones.r1)[np.maximum(cone, 0)]
        ok = np.isfinite(d) & (np.abs(d) <= params.max_move_radii * rloc)
        used = int(ok.sum())
        target = X - np.where(ok, d, 0.0)[:, None] * grad
        # rows without a target pull toward where they are (a zero residual at the current fit)
        V = lu.solve(Sr.T @ target + reg[:, None] * V0)
    for k in range(len(meshes)):
        meshes[k] = meshes[k].with_vertices(V if k == 0 else ops[k - 1] @ meshes[k - 1].vertices)
    return {"rows": int(len(rows)), "rows_with_target": used, "weight": params.weight,
            "base_move_rms_mm": float(np.sqrt(np.mean(np.sum((V - V0) ** 2, axis=1))))}


def _component_cycles(g: VascularGraph) -> list[int]:
    out = []
    for nodes, branches in g.components():
        if branches:
            out.append(len(branches) - len(nodes) + 1)
    return out


def write_mesh_outputs(surface: VesselSurface, out_dir, *, picture: bool = True) -> dict:
    """Write ``base.obj``, ``surface_L{k}.obj``, ``surface.stl``, ``graph.json`` and
    ``mesh_report.json`` (and ``surface.png``) into ``out_dir`` (which must exist).

    Returns the dict of written paths.
    """
    from .graph_io import write_graph_json
    from .polymesh import write_obj, write_stl

    out = Path(out_dir)
    t0 = time.perf_counter()
    paths = {"base": out / "base.obj"}
    write_obj(surface.levels[0], paths["base"])
    for k, m in enumerate(surface.levels[1:], start=1):
        paths[f"L{k}"] = out / f"surface_L{k}.obj"
        write_obj(m, paths[f"L{k}"])
    paths["stl"] = out / "surface.stl"
    write_stl(surface.final, paths["stl"])
    paths["graph"] = out / "graph.json"
    write_graph_json(surface.graph, paths["graph"])
    if picture:
        paths["png"] = out / "surface.png"
        surface.report["picture"] = _surface_picture(surface, paths["png"])
    surface.report.setdefault("seconds", {})["write"] = round(time.perf_counter() - t0, 4)
    paths["report"] = out / "mesh_report.json"
    from ._files import atomic_write_text
    from ._json import dumps

    atomic_write_text(paths["report"], dumps(surface.report))
    return {k: str(v) for k, v in paths.items()}


#: the picture shows the finest level with at most this many triangles (a million-triangle L2
#: looks the same as its L1 at picture size, and takes 4x longer to draw)
PICTURE_MAX_TRIANGLES = 400_000


def _surface_picture(surface, path) -> dict:
    """``surface.png``: lit and shaded by VTK offscreen, two views with scale bars; where no
    offscreen GL context can be made, the matplotlib drawing of :mod:`recon.render`."""
    tris = [len(m.triangulate()[0]) if k else 0 for k, m in enumerate(surface.levels)]
    k = max([j for j in range(len(surface.levels)) if j == 0 or tris[j] <= PICTURE_MAX_TRIANGLES])
    mesh = surface.levels[k]
    g = surface.graph.summary()
    title = (f"vascsim surface L{k}: {g.get('branches', '?')} branches, {g.get('cycles', 0)} cycles, "
             f"{mesh.n_faces} faces")
    try:
        from .render_vtk import render_surfaces_png

        tri, _ = mesh.triangulate()
        render_surfaces_png([{"vertices": mesh.vertices, "faces": tri}], path, title=title)
        return {"renderer": "vtk", "level": k}
    except Exception as e:  # noqa: BLE001 (no offscreen GL here: the plain drawing, and why)
        from .render import render_mesh_png

        render_mesh_png(mesh, path, title=title)
        return {"renderer": "matplotlib", "level": k, "vtk_error": f"{type(e).__name__}: {e}"[:300]}
