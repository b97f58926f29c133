"""Graph to smooth surface (paper §2.2): base mesh, Catmull-Clark levels, checks, outputs.

>>> surface = mesh_graph(graph, levels=2)          # doctest: +SKIP
>>> surface.levels[0]   # L0 quad base mesh (square cross-sections)
>>> surface.levels[2]   # L2: 16-gon cross-sections, = S2 @ S1 @ L0.vertices
"""

from __future__ import annotations

import json
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from .errors import InputError, MeshError
from .graph import VascularGraph
from .sections import SectionParams
from .tiling import TilingParams, tile_graph

__all__ = ["MeshParams", "VesselSurface", "mesh_graph", "write_mesh_outputs", "mesh_report_level"]


@dataclass(frozen=True)
class MeshParams:
    """All parameters of graph-to-surface meshing (defaults: see :class:`TilingParams`)."""

    tiling: TilingParams = field(default_factory=TilingParams)

    @classmethod
    def from_dict(cls, d: dict) -> "MeshParams":
        """From ``{"sections": {...}, "tiling": {...}}`` (e.g. a TOML table); unknown keys raise."""
        d = dict(d or {})
        sec = _dc_from(SectionParams, d.pop("sections", {}), "mesh.sections")
        til = d.pop("tiling", {})
        if not isinstance(til, dict):
            raise InputError(f"[mesh.tiling] parameters: expected a table of parameters, got {til!r}")
        if d:
            raise InputError(f"[mesh] parameters: unknown keys {sorted(d)}; expected 'sections', 'tiling'")
        return cls(tiling=_dc_from(TilingParams, {**til, "sections": sec}, "mesh.tiling"))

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
    if isinstance(d, cls):
        return d
    if not isinstance(d, dict):
        raise InputError(f"[{name}] parameters: expected a table of parameters, got {d!r}")
    names = {f.name for f in fields(cls)}
    bad = sorted(set(d) - names)
    if bad:
        raise InputError(f"[{name}] parameters: unknown keys {bad}; expected some of {sorted(names)}")
    return replace(cls(), **check_param_types(cls, d, name, skip=("sections",)))


_TYPE_WORDS = {"bool": "true or false", "int": "an integer", "float": "a finite number", "str": "a string",
               "tuple": "a list"}


def check_param_types(cls, d: dict, name: str, *, skip=()) -> dict:
    """``d`` (parameters of dataclass ``cls``) with each value checked against its field's type.

    Booleans are refused where a number is expected (``True`` is an ``int`` in Python), strings
    and tables where a number or a flag is, NaN and infinities everywhere; an integral float
    where an integer is expected becomes that integer, an integer where a float is expected a
    float. Fields annotated ``X | None`` also take None. Other annotations are not checked.

    Raises
    ------
    InputError
        One line naming ``[name] key``, the value and the expected type.
    """
    ann = {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
           for f in fields(cls)}
    out = dict(d)
    for key, v in d.items():
        if key in skip or key not in ann:
            continue
        kinds = [t.strip() for t in ann[key].split("|")]
        if v is None and "None" in kinds:
            continue
        kind = next((k for k in kinds if k in _TYPE_WORDS), None)
        if kind is None:
            continue
        ok = False
        if kind == "bool":
            ok = isinstance(v, (bool, np.bool_))
            v = bool(v) if ok else v
        elif kind == "int":
            if isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)):
                ok, v = True, int(v)
            elif isinstance(v, (float, np.floating)) and np.isfinite(v) and float(v).is_integer():
                ok, v = True, int(v)
        elif kind == "float":
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_)):
                ok, v = bool(np.isfinite(v)), float(v)
        elif kind == "str":
            ok = isinstance(v, str)
        elif kind == "tuple":
            ok = isinstance(v, (list, tuple))
        if not ok:
            want = _TYPE_WORDS[kind] + (" or left out (None)" if "None" in kinds else "")
            raise InputError(f"[{name}] {key} = {v!r}: expected {want}")
        out[key] = v
    return out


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
    report = {
        "graph": g.summary(),
        "levels": levels,
        "open_ends": bool(open_ends),
        "params": params.to_dict(),
        "tiling": bm.info,
        "seconds": {"base_mesh": round(t_tile, 4), **{f"subdivide_L{k + 1}": round(t, 4)
                                                        for k, t in enumerate(t_sub)}},
    }
    if check:
        t2 = time.perf_counter()
        report["per_level"] = {f"L{k}": mesh_report_level(m) for k, m in enumerate(meshes)}
        report["seconds"]["checks"] = round(time.perf_counter() - t2, 4)
        expect = sorted(_component_cycles(g))
        fin = report["per_level"][f"L{levels}"]
        got = sorted(fin["genus"]) if isinstance(fin["genus"], list) else [fin["genus"]]
        report["genus_expected"] = expect
        report["genus_matches_graph"] = got == expect
        ok = fin["edge_manifold"] and fin["vertex_manifold"] and fin["oriented"] and got == expect
        ok = ok and (fin["watertight"] or open_ends)
        report["ok"] = bool(ok)
        if not ok:
            raise MeshError(
                "the surface failed its checks: "
                + json.dumps({k: fin[k] for k in ("watertight", "edge_manifold", "vertex_manifold", "oriented")})
                + f", genus {_short_list(got)} (total {sum(got)}) vs graph cycles {_short_list(expect)} "
                f"(total {sum(expect)}) over {len(expect)} components")
    return VesselSurface(g, meshes, ops, bm.sections, report)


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
        from .render import render_mesh_png

        paths["png"] = out / "surface.png"
        k = min(len(surface.levels) - 1, 2)
        render_mesh_png(surface.levels[k], paths["png"], title=f"vascsim surface (L{k})")
    surface.report.setdefault("seconds", {})["write"] = round(time.perf_counter() - t0, 4)
    paths["report"] = out / "mesh_report.json"
    paths["report"].write_text(json.dumps(surface.report, indent=1, default=_json_default))
    return {k: str(v) for k, v in paths.items()}


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
