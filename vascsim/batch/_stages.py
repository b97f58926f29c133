"""The stages of one case, each a call of the library (:mod:`vascsim.pipeline` and below)."""

from __future__ import annotations

from pathlib import Path

from ._manifest import _USD_FORMATS, DEFAULT_HARNESS_STEPS, CaseSpec

# =========================================================================== stages
class _Case:
    """Mutable state of one case while its stages run (inside the worker)."""

    def __init__(self, spec: CaseSpec, tmp: Path):
        self.spec = spec
        self.tmp = tmp
        self.volume = None
        self.graph = None
        self.surface = None
        self.scene = None           # scenes.Scene, in memory
        self.drawn: dict | None = None
        self.quality: dict = {}
        self.details: dict = {}


def _write_json(path: Path, obj) -> None:
    from recon._files import atomic_write_text
    from recon._json import dumps

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, dumps(obj))


def _stage_load(c: _Case) -> str:
    s = c.spec
    if s.kind == "graph":
        from recon.graph_io import read_graph

        c.graph = read_graph(s.input, units=s.units)
        c.details["input_graph"] = c.graph.summary()
    else:
        from recon.volume import read_volume

        c.volume = read_volume(s.input)
        c.details["input_volume"] = {"shape_zyx": list(c.volume.shape), "spacing_xyz_mm": c.volume.spacing.tolist()}
    return "ok"


def _stage_variant(c: _Case) -> str:
    s = c.spec
    if s.variant is None:
        return "skipped: no variant asked"
    from recon.variants import noisy_volume, random_variant

    if s.kind == "graph":
        c.graph, c.drawn = random_variant(c.graph, s.variant_spec, s.variant_seed)
        return "ok"
    _, c.drawn = random_variant(None, s.variant_spec, s.variant_seed)
    if "noise_sd" in c.drawn:
        c.volume = noisy_volume(c.volume, noise_sd=c.drawn["noise_sd"], seed=c.drawn["noise_seed"])
    pending = "; graph changes follow the reconstruction" if s.variant_spec.changes_graph else ""
    return "ok" + pending


def _topology(g) -> dict:
    s = g.summary()
    return {k: s[k] for k in ("ends", "joints", "cycles", "components")}


def _stage_reconstruct(c: _Case) -> str:
    s = c.spec
    if s.kind == "graph":
        return "skipped: not applicable (graph input)"
    from recon.reconstruct import ReconstructParams
    from recon.reconstruct import reconstruct as fn

    cfg = {k: v for k, v in s.config.items() if k not in ("mesh", "scene")}
    params = ReconstructParams.from_dict({**cfg, "mesh_levels": None})
    res = fn(c.volume, params)
    c.volume = None
    out = c.tmp / "reconstruct"
    out.mkdir()
    from recon.graph_io import write_graph

    write_graph(res.graph, out / "graph.json")
    _write_json(out / "reconstruct_report.json", res.report)
    c.graph = res.graph
    c.details["reconstruct_peak_mb"] = res.report.get("peak_rss_mb")
    summ = res.graph.summary()
    c.quality.update(branches=summ["branches"], cycles=summ["cycles"])
    if s.truth:
        from recon.graph_io import read_graph

        truth = read_graph(s.truth)
        got, want = _topology(res.graph), _topology(truth)
        c.quality["topology_match"] = got == want
        c.details["topology"] = {"reconstructed": got, "truth": want}
    if s.variant is not None and s.variant_spec.changes_graph:
        from recon.variants import random_variant

        c.graph, c.drawn = random_variant(c.graph, s.variant_spec, s.variant_seed)
    return "ok"


def _stage_mesh(c: _Case) -> str:
    s = c.spec
    from recon.mesh import MeshParams, mesh_graph, write_mesh_outputs

    params = MeshParams.from_dict(s.config["mesh"]) if "mesh" in s.config else MeshParams()
    c.surface = mesh_graph(c.graph, levels=s.levels, open_ends=s.open_ends, params=params)
    out = c.tmp / "mesh"
    out.mkdir()
    write_mesh_outputs(c.surface, out, picture=s.picture)
    rep = c.surface.report
    fin = rep["per_level"][f"L{s.levels}"]
    c.quality.update(watertight=bool(fin["watertight"]), manifold=bool(fin["manifold"]),
                     genus=fin.get("genus_total"), genus_expected=sum(rep.get("genus_expected") or []) or 0,
                     genus_match=bool(rep.get("genus_matches_graph")), mesh_faces=int(fin["faces"]))
    c.quality.setdefault("branches", rep["graph"]["branches"])
    c.quality.setdefault("cycles", rep["graph"]["cycles"])
    return "ok"


def _stage_scene(c: _Case) -> str:
    s = c.spec
    from scenes.build import SceneParams, assemble_scene

    formats = list(s.formats)
    note = ""
    kw = dict(s.config.get("scene", {}))
    if s.push_steps is not None:
        kw["push_steps"] = s.push_steps
    if s.inlet is not None:
        kw["inlet_node"] = s.inlet
    params = SceneParams.from_dict(kw)
    wire = s.wire
    if wire is not None and not c.graph.ends():
        wire = None
        note += "; no guidewire: the vessel has no open end to insert it from"
    out = c.tmp / "scene"
    out.mkdir()
    c.scene = assemble_scene(c.graph, c.surface, wire=wire, params=params, name=s.name,
                             push_check="mjcf" in formats or "png" in formats)
    rep = c.scene.write(out, formats=formats)
    walls, lumen = rep.get("walls", {}), rep.get("lumen", {})
    c.quality.update(lumen_proxies=lumen.get("count"), wall_proxies=walls.get("count"),
                     lumen_dev_max_mm=_round(lumen.get("deviation", {}).get("max_mm")),
                     gap_below_instrument=walls.get("gap_below_instrument"))
    if "push" in rep:
        c.quality["push_inside"] = rep["push"].get("inside")
    if "usd" in rep:
        c.quality["usd_validation_errors"] = rep["usd"].get("validation_error_count")
    return "ok" + note


def _stage_harness(c: _Case) -> str:
    """A short guidewire run on the case's scene (:func:`vascsim.scenario.run_scenario`), written by
    :func:`vascsim.scenario.write_run` into ``harness/`` (``summary.json``, ``contacts.npz``; ``run.usda``
    when the case asks for USD, ``frames.png`` with ``picture``)."""
    s = c.spec
    from ..pipeline import scene_from_built
    from ..scenario import run_scenario, write_run

    if c.scene is None:
        return "skipped: needs the scene"
    if c.scene.wire is None:
        return "skipped: the scene has no guidewire"
    out = c.tmp / "harness"
    out.mkdir()
    kw = {"steps": s.harness_steps or DEFAULT_HARNESS_STEPS, "seed": s.seed}
    if s.target is not None:
        kw["target"] = s.target
    if s.harness_mode is not None:
        kw["mode"] = s.harness_mode
    res = run_scenario(scene_from_built(c.scene), **kw)
    usd = any(f in _USD_FORMATS for f in s.formats)
    summ = write_run(res, out, png=s.picture, usd=usd)
    c.quality.update(harness_reached=summ.get("reached_target"), harness_escaped=summ.get("escaped"),
                     harness_max_penetration_mm=_round(summ.get("max_penetration_mm")),
                     harness_steps=summ.get("steps"))
    c.details["harness"] = {k: summ.get(k) for k in ("stop_reason", "target", "mode", "path_length_mm",
                                                     "progress_mm", "p95_penetration_mm", "contacts",
                                                     "steps_per_second")}
    return "ok"


def _round(v, nd=4):
    return None if v is None else round(float(v), nd)


_RUNNERS = {"load": _stage_load, "variant": _stage_variant, "reconstruct": _stage_reconstruct,
            "mesh": _stage_mesh, "scene": _stage_scene, "harness": _stage_harness}
