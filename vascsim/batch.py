"""Cohorts: many scans or skeletons (or randomised variants of one) into scenes, on Dask.

A *manifest* (CSV or TOML) lists inputs, each with optional per-case parameters; a row
may ask for K randomised variants of its anatomy (:mod:`recon.variants`), each
reproducible from its seed. Every case runs its stages, called by name,

``load`` -> ``variant`` -> ``reconstruct`` (volumes) -> ``mesh`` -> ``scene`` -> ``harness``

into ``DIR/<case>/``. The stages are the library's own (:mod:`vascsim.pipeline`): the scene is
assembled in memory and its harness run drives that same in-memory scene.

The engine is ``dask.distributed``: a ``LocalCluster`` on this machine by default
(``workers`` processes of one thread each, ``memory_limit`` each), or an existing
scheduler (``scheduler="tcp://host:8786"``), so the same call scales to a cluster. The
output folder must then be visible at the same path from every worker.

Reliability
-----------
* One failing case never stops the batch: its traceback goes to ``DIR/<case>/error.txt``,
  its one-line error to the summaries.
* Memory: each case runs under a data-segment limit (``RLIMIT_DATA``) sized so that the
  worker process stays within its memory limit, so a case needing more fails with a
  ``MemoryError`` record while the worker lives on (dask's own limit stays as a backstop).
  ``--memory-limit`` is the worker's limit; a manifest's ``memory_limit`` column lowers it
  for one case.
* Resumable: a case is built in a temporary folder beside ``DIR/<case>`` and moved into
  place whole; ``DIR/<case>/outputs.json`` (written last) lists every file with its size
  and SHA-256, the case parameters' hash and the input's fingerprint. A rerun skips a case
  only when all of that still matches (checked, not assumed), and redoes a half-written,
  corrupted, changed or failed one. ``force=True`` redoes everything.
* ``DIR/batch.json`` and ``DIR/batch.csv``: per case status (``ok`` or ``error``), what the run did (``ran``, ``skipped: complete``),
  wall and CPU seconds, peak memory (the resident peak of the process that ran the case,
  the worker's own few hundred MB included) and the quality figures (watertight, manifold,
  genus and whether it matches the graph's cycles, topology against a truth graph, proxy
  counts, lumen deviation, push check, harness result); rewritten as cases finish, so an
  interrupted batch leaves a summary too. ``DIR/<case>/status.json`` has the details per stage.

Manifest columns (CSV header, or keys of TOML ``[[case]]`` tables, with a ``[defaults]``
table for all rows); only ``input`` is required:

``case`` name (default: the input's stem; letters, digits, ``_``, ``-``) ·
``input`` path (relative to the manifest) · ``kind`` graph|volume (default from the
extension) · ``units`` of a .swc/.vtp · ``truth`` graph file to compare a reconstruction
with · ``config`` TOML file (or TOML inline table) with ``[enhance]``..``[radius]``
(:class:`recon.reconstruct.ReconstructParams`) and ``[mesh.sections]``/``[mesh.tiling]``
(:class:`recon.mesh.MeshParams`) and ``[scene]`` (:class:`scenes.build.SceneParams`) ·
``stages`` subset of reconstruct, mesh, scene, harness (space- or ``;``-separated in CSV) ·
``levels`` Catmull-Clark levels (2) · ``open_ends`` · ``picture`` (write PNGs; false) ·
``formats`` scene formats (mjcf,usd) · ``wire`` preset or none (0.035) · ``push_steps`` ·
``inlet`` node · ``harness_steps`` (1000) · ``harness_mode`` native|query · ``target`` ·
``memory_limit`` (e.g. 2GB) · variants: ``variants`` K, ``seed``, ``radius_scale``,
``stenosis`` (severity), ``stenosis_branch``, ``stenosis_position``,
``stenosis_length_mm``, ``angle_jitter_deg``, ``noise_sd`` (volumes); a range is
``low:high`` in CSV or ``[low, high]`` in TOML. Variant ``i`` of a row draws from
``SeedSequence([seed, i])``.

Example (CSV; the TOML form has the same keys)::

    case,input,levels,variants,seed,radius_scale,stenosis,angle_jitter_deg,truth
    willis,demo.json,2,100,1,0.85:1.15,0.2:0.6,5,
    p7,scans/p7.nii.gz,2,,,,,,scans/p7_truth.json

gives ``willis_v000`` .. ``willis_v099`` (variants of one anatomy) and ``p7`` (a scan,
reconstructed, its topology compared with the truth graph).
"""

from __future__ import annotations

import contextlib
import csv
import gc
import hashlib
import io
import json
import os
import re
import shutil
import sys
import threading
import time
import tomllib
import traceback
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

from recon.errors import InputError
from recon.variants import VariantSpec

__all__ = ["CaseSpec", "STAGES", "PIPELINE_STAGES", "SUMMARY_COLUMNS", "read_manifest", "case_complete", "run_case", "run_batch", "local_cluster", "CLUSTER_CONFIG",
           "parse_memory", "DEFAULT_HARNESS_STEPS"]

#: Every stage of a case, in order; ``load`` and ``variant`` always run.
STAGES = ("load", "variant", "reconstruct", "mesh", "scene", "harness")
#: Stages a manifest row may choose (``stages`` column).
PIPELINE_STAGES = ("reconstruct", "mesh", "scene", "harness")

_USD_FORMATS = ("usd", "usdc", "usdz")
#: Steps of the harness check when a case does not say (1 s of simulated time at MuJoCo's 1 ms).
DEFAULT_HARNESS_STEPS = 1000

_GRAPH_SUFFIXES = (".json", ".swc", ".vtp")
_VOLUME_SUFFIXES = (".nii.gz", ".nii", ".mha", ".mhd", ".nrrd", ".nhdr", ".npz", ".dcm")
_NAME_RE = re.compile(r"^[A-Za-z0-9_-]+$")

SUMMARY_COLUMNS = (
    "case", "status", "action", "error_type", "error", "input", "kind", "variant", "seed", "seconds", "cpu_seconds",
    "peak_mb", "memory_limit_mb", "worker", "stage_load", "stage_variant", "stage_reconstruct", "stage_mesh",
    "stage_scene", "stage_harness", "branches", "cycles", "topology_match", "watertight", "manifold", "genus",
    "genus_expected", "genus_match", "mesh_faces", "lumen_proxies", "wall_proxies", "lumen_dev_max_mm",
    "gap_below_instrument", "push_inside", "usd_validation_errors", "harness_reached", "harness_escaped",
    "harness_max_penetration_mm", "harness_steps")


# =========================================================================== manifest
@dataclass(frozen=True)
class CaseSpec:
    """One case of a batch: an input, its stage parameters and (optionally) a variant.

    ``input`` and ``truth`` are absolute paths; ``config`` is the parsed TOML content.
    ``variant`` is the variant index of its row (None: the input as it is), drawn from
    ``SeedSequence([seed, variant])``.
    """

    name: str
    input: str
    kind: str
    units: str = "mm"
    truth: str | None = None
    config: dict = field(default_factory=dict)
    stages: tuple = PIPELINE_STAGES
    levels: int = 2
    open_ends: bool = False
    picture: bool = False
    formats: tuple = ("mjcf", "usd")
    wire: str | None = "0.035"
    push_steps: int | None = None
    inlet: int | None = None
    harness_steps: int | None = None
    harness_mode: str | None = None
    target: str | None = None
    memory_limit: int | None = None
    seed: int = 0
    variant: int | None = None
    variant_spec: VariantSpec | None = None
    row: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["stages"], d["formats"] = list(self.stages), list(self.formats)
        d["variant_spec"] = self.variant_spec.to_dict() if self.variant_spec is not None else None
        return d

    def spec_hash(self) -> str:
        """SHA-256 of everything that decides the outputs (not the manifest row number)."""
        d = self.to_dict()
        d.pop("row")
        d.pop("memory_limit")
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()

    @property
    def variant_seed(self):
        return [int(self.seed), int(self.variant)] if self.variant is not None else None


def parse_memory(value, name: str = "memory_limit") -> int | None:
    """``"4GB"``, ``"500MiB"``, ``"2e9"`` or an int (bytes) -> bytes; None/"" -> None."""
    if value is None or (isinstance(value, str) and value.strip().lower() in ("", "none", "auto")):
        return None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        n = int(value)
    else:
        from dask.utils import parse_bytes

        try:
            n = int(parse_bytes(str(value).strip()))
        except (ValueError, TypeError):
            raise InputError(f"{name}={value!r}; expected a size such as 4GB, 500MB or a number of bytes") from None
    if n <= 0:
        raise InputError(f"{name}={value!r}; expected a positive size")
    return n


def _bool(v, name):
    if isinstance(v, bool):
        return v
    s = str(v).strip().lower()
    if s in ("1", "true", "yes", "y", "on"):
        return True
    if s in ("0", "false", "no", "n", "off"):
        return False
    raise InputError(f"{name}={v!r}; expected true or false")


def _int(v, name, lo=None):
    try:
        f = float(v)
        i = int(f)
        if i != f:
            raise ValueError
    except (TypeError, ValueError):
        raise InputError(f"{name}={v!r}; expected an integer") from None
    if lo is not None and i < lo:
        raise InputError(f"{name}={v!r}; expected an integer >= {lo}")
    return i


def _list(v, name, allowed):
    items = v if isinstance(v, (list, tuple)) else [s for s in re.split(r"[,;\s]+", str(v)) if s]
    items = [str(s).strip().lower() for s in items]
    bad = [s for s in items if s not in allowed]
    if bad:
        raise InputError(f"{name}={v!r}: unknown {bad}; expected some of {list(allowed)}")
    return tuple(dict.fromkeys(items))


_VARIANT_KEYS = ("radius_scale", "stenosis", "stenosis_branch", "stenosis_position", "stenosis_length_mm",
                 "angle_jitter_deg", "noise_sd")
_COLUMNS = ("case", "input", "kind", "units", "truth", "config", "stages", "levels", "open_ends", "picture",
            "formats", "wire", "push_steps", "inlet", "harness_steps", "harness_mode", "target", "memory_limit",
            "variants", "seed") + _VARIANT_KEYS


def _input_kind(path: str) -> str | None:
    low = path.lower()
    if low.endswith(_GRAPH_SUFFIXES):
        return "graph"
    if low.endswith(_VOLUME_SUFFIXES) or os.path.isdir(path):
        return "volume"
    return None


def _stem(path: str) -> str:
    name = os.path.basename(os.path.normpath(path))
    for s in sorted(_GRAPH_SUFFIXES + _VOLUME_SUFFIXES, key=len, reverse=True):
        if name.lower().endswith(s):
            name = name[: -len(s)]
            break
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "case"


def _load_config(value, base: Path, where: str) -> dict:
    if value is None or value == "":
        return {}
    if isinstance(value, dict):
        return value
    p = Path(str(value))
    p = p if p.is_absolute() else base / p
    try:
        with open(p, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"{where}: config={str(value)!r}: no such file ({p})") from None
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise InputError(f"{where}: config={str(value)!r}: cannot read TOML ({e})") from None


def _check_config(cfg: dict, where: str) -> None:
    """Validate a case config early, so a typo fails the manifest, not every case."""
    from recon.mesh import MeshParams

    cfg = dict(cfg)
    mesh = cfg.pop("mesh", None)
    scene = cfg.pop("scene", None)
    try:
        if mesh is not None:
            MeshParams.from_dict(mesh)
        if scene is not None and not isinstance(scene, dict):
            raise InputError(f"[scene] must be a table, got {scene!r}")
        if cfg:
            from recon.reconstruct import ReconstructParams

            ReconstructParams.from_dict({**cfg, "mesh_levels": None})
    except InputError as e:
        raise InputError(f"{where}: config: {e}") from None


def _row_to_cases(raw: dict, base: Path, where: str, row: int) -> list[CaseSpec]:
    unknown = sorted(k for k in raw if k not in _COLUMNS)
    if unknown:
        raise InputError(f"{where}: unknown column(s) {unknown}; expected some of {list(_COLUMNS)}")
    d = {k: v for k, v in raw.items() if v is not None and not (isinstance(v, str) and v.strip() == "")}
    if "input" not in d:
        raise InputError(f"{where}: no input (every row needs an 'input' path)")
    inp = Path(str(d["input"]).strip())
    inp = inp if inp.is_absolute() else base / inp
    inp_s = str(inp.resolve()) if inp.exists() else str(inp.absolute())
    kind = str(d.get("kind", "")).strip().lower() or _input_kind(inp_s)
    if kind not in ("graph", "volume"):
        raise InputError(f"{where}: input={str(d['input'])!r}: cannot tell a graph from a volume by its name; "
                         "add kind=graph or kind=volume")
    name = str(d.get("case", "")).strip() or _stem(inp_s)
    if not _NAME_RE.match(name):
        raise InputError(f"{where}: case={name!r}; expected letters, digits, '_' or '-' only")
    kw: dict = {"name": name, "input": inp_s, "kind": kind, "row": row}
    if "units" in d:
        u = str(d["units"]).strip()
        if u not in ("um", "mm", "cm", "m"):
            raise InputError(f"{where}: units={u!r}; expected um, mm, cm or m")
        kw["units"] = u
    if "truth" in d:
        t = Path(str(d["truth"]).strip())
        kw["truth"] = str((t if t.is_absolute() else base / t).absolute())
    cfg = _load_config(d.get("config"), base, where)
    _check_config(cfg, where)
    kw["config"] = cfg
    stages = _list(d["stages"], f"{where}: stages", PIPELINE_STAGES) if "stages" in d else PIPELINE_STAGES
    if kind == "volume" and "reconstruct" not in stages:
        stages = ("reconstruct",) + stages
    for need, needed in (("scene", "mesh"), ("harness", "scene")):
        if need in stages and needed not in stages:
            raise InputError(f"{where}: stages={list(stages)}: '{need}' needs '{needed}'")
    kw["stages"] = tuple(s for s in PIPELINE_STAGES if s in stages)
    if "levels" in d:
        kw["levels"] = _int(d["levels"], f"{where}: levels", lo=0)
        if kw["levels"] > 6:
            raise InputError(f"{where}: levels={kw['levels']}; expected 0..6")
    for b in ("open_ends", "picture"):
        if b in d:
            kw[b] = _bool(d[b], f"{where}: {b}")
    if "formats" in d:
        kw["formats"] = _list(d["formats"], f"{where}: formats", ("mjcf", "usd", "usdc", "usdz", "png"))
    if "wire" in d:
        w = str(d["wire"]).strip()
        kw["wire"] = None if w.lower() in ("none", "off", "no") else w
    for k in ("push_steps", "harness_steps"):
        if k in d:
            kw[k] = _int(d[k], f"{where}: {k}", lo=1)
    if "inlet" in d:
        kw["inlet"] = _int(d["inlet"], f"{where}: inlet", lo=0)
    if "harness_mode" in d:
        m = str(d["harness_mode"]).strip().lower()
        if m not in ("native", "query"):
            raise InputError(f"{where}: harness_mode={m!r}; expected native or query")
        kw["harness_mode"] = m
    if "target" in d:
        kw["target"] = str(d["target"]).strip()
    if "memory_limit" in d:
        kw["memory_limit"] = parse_memory(d["memory_limit"], f"{where}: memory_limit")
    kw["seed"] = _int(d.get("seed", 0), f"{where}: seed", lo=0)

    vkw = {k: d[k] for k in _VARIANT_KEYS if k in d}
    n_var = _int(d["variants"], f"{where}: variants", lo=0) if "variants" in d else None
    if n_var == 0 and vkw:
        raise InputError(f"{where}: variants=0 but variant parameters {sorted(vkw)} are given")
    if not vkw:
        if n_var:
            raise InputError(f"{where}: variants={n_var} but no variant parameter is given (one of "
                             f"{list(_VARIANT_KEYS)})")
        return [CaseSpec(**kw)]
    try:
        vspec = VariantSpec(**vkw)
    except InputError as e:
        raise InputError(f"{where}: {e}") from None
    if vspec.noise_sd is not None and kind != "volume":
        raise InputError(f"{where}: noise_sd applies to volume inputs; {name!r} is a {kind}")
    if n_var is None:
        return [CaseSpec(**kw, variant=0, variant_spec=vspec)]
    return [CaseSpec(**{**kw, "name": f"{name}_v{i:03d}"}, variant=i, variant_spec=vspec) for i in range(n_var)]


def read_manifest(path) -> list[CaseSpec]:
    """Read a CSV or TOML manifest into case specs (variants expanded, names unique).

    Raises :class:`InputError` naming the row and column of anything unusable. Inputs are
    not opened here: an unreadable input is that case's error, not the batch's.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"MANIFEST {path}: no such file")
    base = path.parent.resolve()
    rows: list[tuple[str, dict]] = []
    if path.suffix.lower() == ".toml":
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise InputError(f"MANIFEST {path}: not valid TOML ({e})") from None
        defaults = doc.pop("defaults", {})
        table = doc.pop("case", None) or doc.pop("cases", None)
        if doc:
            raise InputError(f"MANIFEST {path}: unknown top-level key(s) {sorted(doc)}; expected [defaults] and "
                             "[[case]] tables")
        if not isinstance(table, list) or not table:
            raise InputError(f"MANIFEST {path}: no [[case]] tables")
        for i, t in enumerate(table, start=1):
            rows.append((f"{path.name} case {i}", {**defaults, **t}))
    elif path.suffix.lower() in (".csv", ".tsv", ".txt"):
        text = path.read_text(encoding="utf-8-sig")
        lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        if not lines:
            raise InputError(f"MANIFEST {path}: empty")
        delim = "\t" if path.suffix.lower() == ".tsv" else ","
        reader = csv.DictReader(io.StringIO("\n".join(lines)), delimiter=delim)
        reader.fieldnames = [c.strip() for c in (reader.fieldnames or [])]
        for i, r in enumerate(reader, start=2):
            if None in r:
                raise InputError(f"MANIFEST {path} row {i}: more cells than header columns")
            rows.append((f"{path.name} row {i}", {k: (v.strip() if isinstance(v, str) else v) for k, v in r.items()}))
    else:
        raise InputError(f"MANIFEST {path}: expected a .csv, .tsv or .toml file")
    cases: list[CaseSpec] = []
    first: dict[str, str] = {}
    for n, (where, raw) in enumerate(rows, start=1):
        for c in _row_to_cases(raw, base, where, n):
            if c.name in first:
                raise InputError(f"{where}: case name {c.name!r} is already used by {first[c.name]}; "
                                 "give the rows distinct 'case' names")
            first[c.name] = where
            cases.append(c)
    if not cases:
        raise InputError(f"MANIFEST {path}: no cases")
    return cases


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
    if isinstance(kw.get("proxies"), dict) or isinstance(kw.get("options"), dict):
        from scenes.mjcf import SceneOptions
        from scenes.proxies import ProxyParams

        try:
            if isinstance(kw.get("proxies"), dict):
                kw["proxies"] = ProxyParams(**kw["proxies"])
            if isinstance(kw.get("options"), dict):
                kw["options"] = SceneOptions(**kw["options"])
        except TypeError as e:
            raise InputError(f"[scene.proxies]/[scene.options] parameters: {e}") from None
    if s.push_steps is not None:
        kw["push_steps"] = s.push_steps
    if s.inlet is not None:
        kw["inlet_node"] = s.inlet
    try:
        params = SceneParams(**kw)
    except TypeError as e:
        raise InputError(f"[scene] parameters: {e}") from None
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
    from .pipeline import scene_from_built
    from .scenario import run_scenario, write_run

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


# =========================================================================== memory
def _proc_status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _peak_mb() -> float | None:
    kb = _proc_status_kb("VmHWM")
    if kb is None:
        try:
            import resource

            kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        except Exception:  # pragma: no cover
            return None
    return round(kb / 1024.0, 1)


def _trim_heap() -> None:
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def _memory_cap(limit_bytes: int | None):
    """Cap this process's data segment so its resident size stays under ``limit_bytes``.

    The soft ``RLIMIT_DATA`` becomes the current data size plus the room left below
    the limit (``limit - current RSS``); allocations past it raise ``MemoryError`` in
    the allocating thread. Yields a dict with what was set (``None`` values when no
    cap could be set). The previous limit is restored on exit.
    """
    info = {"limit_mb": None, "mechanism": None}
    if not limit_bytes:
        yield info
        return
    try:
        import resource
    except ImportError:  # pragma: no cover (not POSIX)
        yield info
        return
    data_kb, rss_kb = _proc_status_kb("VmData"), _proc_status_kb("VmRSS")
    old = resource.getrlimit(resource.RLIMIT_DATA)
    if data_kb is None or rss_kb is None:
        yield info
        return
    room = max(int(limit_bytes) - rss_kb * 1024, 16 << 20)
    soft = data_kb * 1024 + room
    if old[1] != resource.RLIM_INFINITY:
        soft = min(soft, old[1])
    try:
        resource.setrlimit(resource.RLIMIT_DATA, (soft, old[1]))
    except (ValueError, OSError):
        yield info
        return
    info.update(limit_mb=round(limit_bytes / 2**20, 1), mechanism="RLIMIT_DATA",
                room_mb=round(room / 2**20, 1), baseline_rss_mb=round(rss_kb / 1024, 1))
    try:
        yield info
    finally:
        resource.setrlimit(resource.RLIMIT_DATA, old)


def _worker_memory_limit() -> tuple[int | None, str]:
    """(bytes a case may bring this worker process to, worker address) under dask, else (None, "local").

    That is the worker's memory limit times dask's terminate fraction (the nanny restarts a worker
    above it), less 5 % for memory the cap cannot see (shared libraries mapped during the case).
    """
    try:
        from distributed import get_worker

        w = get_worker()
    except (ImportError, ValueError):
        return None, "local"
    lim = getattr(getattr(w, "memory_manager", None), "memory_limit", None) or getattr(w, "memory_limit", None)
    if not lim:
        return None, str(w.address)
    import dask

    frac = dask.config.get("distributed.worker.memory.terminate", None)
    frac = float(frac) if frac else 1.0
    return int(lim * min(frac, 1.0) * 0.95), str(w.address)


# =========================================================================== completeness
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _input_fingerprint(path: str) -> dict:
    p = Path(path)
    if p.is_file():
        return {"size": p.stat().st_size, "sha256": _sha256(p)}
    if p.is_dir():
        h = hashlib.sha256()
        size = 0
        for q in sorted(x for x in p.rglob("*") if x.is_file()):
            h.update(str(q.relative_to(p)).encode() + b"\0" + _sha256(q).encode())
            size += q.stat().st_size
        return {"size": size, "sha256": h.hexdigest(), "files": "directory"}
    return {"missing": True}


def _file_list(root: Path, *, hashes: bool = True) -> dict:
    files = {}
    for q in sorted(x for x in root.rglob("*") if x.is_file()):
        rel = q.relative_to(root).as_posix()
        if rel == "outputs.json":
            continue
        files[rel] = {"size": q.stat().st_size, **({"sha256": _sha256(q)} if hashes else {})}
    return files


def case_complete(case_dir, spec: CaseSpec, *, verify: str = "hash") -> tuple[bool, str]:
    """Whether ``case_dir`` holds the complete outputs of ``spec``; ``(ok, reason)``.

    Complete means: ``outputs.json`` is there and parses; it was written for the same case
    parameters (hash) and the same input content (size + SHA-256); every file it lists
    exists with its recorded size and (``verify="hash"``) SHA-256.
    """
    case_dir = Path(case_dir)
    man_path = case_dir / "outputs.json"
    if not case_dir.is_dir():
        return False, "no output folder"
    if not man_path.is_file():
        return False, "no outputs.json (half-written or failed)"
    try:
        man = json.loads(man_path.read_text(encoding="utf-8"))
        files = man["files"]
    except (OSError, ValueError, KeyError, TypeError):
        return False, "outputs.json is unreadable"
    if man.get("spec_hash") != spec.spec_hash():
        return False, "case parameters changed"
    if man.get("input") != _input_fingerprint(spec.input):
        return False, "input changed"
    for rel, want in files.items():
        q = case_dir / rel
        if not q.is_file():
            return False, f"{rel} is missing"
        if q.stat().st_size != want.get("size"):
            return False, f"{rel} has {q.stat().st_size} bytes, expected {want.get('size')}"
        if verify == "hash" and _sha256(q) != want.get("sha256"):
            return False, f"{rel} content differs from its recorded SHA-256"
    return True, "complete"


def _remove_stale(out: Path, name: str) -> list[str]:
    gone = []
    for q in out.glob(f".{name}.*"):
        if q.name.endswith(".partial") or ".old" in q.name[len(name) + 1:]:
            shutil.rmtree(q, ignore_errors=True)
            gone.append(q.name)
    return gone


# =========================================================================== one case
_CASE_LOCK = threading.Lock()  # one case at a time per process: memory caps and peaks are per process


def _record(spec: CaseSpec, status: dict, action: str) -> dict:
    """Flat summary row of a case from its status dict."""
    r = {k: None for k in SUMMARY_COLUMNS}
    r.update(case=spec.name, input=spec.input, kind=spec.kind, variant=spec.variant,
             seed=spec.seed if spec.variant is not None else None, action=action)
    for k in ("status", "error_type", "error", "seconds", "cpu_seconds", "peak_mb", "memory_limit_mb", "worker"):
        r[k] = status.get(k)
    for st, v in status.get("stages", {}).items():
        r[f"stage_{st}"] = v.get("status") if isinstance(v, dict) else v
    for k, v in status.get("quality", {}).items():
        if k in r:
            r[k] = v
    return r


def run_case(spec: CaseSpec, out, *, force: bool = False, memory_limit: int | None = None,
             verify: str = "hash") -> dict:
    """Run (or skip, when complete) one case into ``out/<spec.name>``; returns its summary row.

    Never raises for a failure of the case itself: the error is in the row and in
    ``out/<case>/error.txt``. ``memory_limit`` (bytes) caps the case below the worker's
    own limit.
    """
    out = Path(out)
    case_dir = out / spec.name
    with _CASE_LOCK:
        if not force:
            ok, why = case_complete(case_dir, spec, verify=verify)
            if ok:
                try:
                    prev = json.loads((case_dir / "status.json").read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    prev = {"status": "ok"}
                return _record(spec, prev, "skipped: complete")
        else:
            why = "forced"
        return _run_case_locked(spec, out, case_dir, why, memory_limit)


def _run_case_locked(spec, out, case_dir, why, memory_limit):
    from ._outdir import staged_output_dir

    out.mkdir(parents=True, exist_ok=True)
    stale = _remove_stale(out, spec.name)
    worker_limit, worker = _worker_memory_limit()
    limits = [v for v in (worker_limit, memory_limit, spec.memory_limit) if v]
    limit = min(limits) if limits else None
    t_case, cpu_case = time.perf_counter(), time.process_time()
    status: dict = {"case": spec.name, "status": None, "error_type": None, "error": None, "worker": worker,
                    "host": os.uname().nodename, "pid": os.getpid(), "redo_reason": why, "removed_stale": stale,
                    "stages": {}, "quality": {}, "spec": spec.to_dict()}
    error_text = None
    _trim_heap()
    with staged_output_dir(case_dir, force=True) as tmp:
        tmp = Path(tmp)
        c = _Case(spec, tmp)
        _reset_peak()
        peak = _peak_mb()
        failed = None
        with _memory_cap(limit) as cap:
            for name in STAGES:
                if name in PIPELINE_STAGES and name not in spec.stages:
                    status["stages"][name] = {"status": "skipped: not requested"}
                    continue
                if failed is not None:
                    status["stages"][name] = {"status": f"not run ({failed} failed)"}
                    continue
                blocked = _blocked_by(name, status["stages"], spec)
                if blocked:
                    status["stages"][name] = {"status": f"skipped: needs {blocked}"}
                    continue
                _reset_peak()
                t0 = time.perf_counter()
                try:
                    st = _RUNNERS[name](c)
                except BaseException as e:  # noqa: BLE001 (one case must never stop the batch)
                    if isinstance(e, KeyboardInterrupt):
                        raise
                    failed = name
                    st = "error"
                    status["error_type"] = type(e).__name__
                    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
                    if isinstance(e, MemoryError):
                        msg = (f"the case needs more memory than its cap of {cap['limit_mb'] or '?'} MB for the "
                               f"worker process ({cap.get('baseline_rss_mb', '?')} MB were in use when it started; "
                               f"stage {name}: {msg or 'allocation failed'})")
                    status["error"] = f"stage {name}: {type(e).__name__}: {msg}" if not isinstance(e, MemoryError) \
                        else msg
                    try:
                        error_text = "".join(traceback.format_exception(type(e), e, e.__traceback__))
                    except MemoryError:  # still under the cap: keep what can be kept
                        error_text = f"{type(e).__name__} (no traceback: out of memory formatting it)\n"
                    del e
                    c.volume = c.surface = c.scene = None
                    _trim_heap()
                stage_peak = _peak_mb()
                peaks = [p for p in (peak, stage_peak, c.details.pop("reconstruct_peak_mb", None)) if p is not None]
                peak = max(peaks) if peaks else None
                status["stages"][name] = {"status": st, "seconds": round(time.perf_counter() - t0, 3),
                                          "peak_mb": stage_peak}
            cap_info = dict(cap)
        if c.graph is not None and failed is None:
            from recon.graph_io import write_graph

            write_graph(c.graph, tmp / "graph.json")
        status["quality"] = c.quality
        status["details"] = c.details
        status["variant"] = c.drawn
        status["memory"] = cap_info
        status["memory_limit_mb"] = cap_info.get("limit_mb") or (round(limit / 2**20, 1) if limit else None)
        status["peak_mb"] = peak
        status["status"] = "error" if failed is not None else "ok"
        status["seconds"] = round(time.perf_counter() - t_case, 3)
        status["cpu_seconds"] = round(time.process_time() - cpu_case, 3)  # this process, all its threads
        if error_text is not None:
            (tmp / "error.txt").write_text(f"{status['error']}\n\n{error_text}", encoding="utf-8")
        _write_json(tmp / "status.json", status)
        if failed is None:
            _write_json(tmp / "outputs.json", {
                "case": spec.name, "spec_hash": spec.spec_hash(), "input": _input_fingerprint(spec.input),
                "vascsim": _version(),
                "files": _file_list(tmp, hashes=True)})
        c = None
    _trim_heap()
    return _record(spec, status, "ran")


def _blocked_by(name: str, stages: dict, spec: CaseSpec) -> str | None:
    """The earlier stage ``name`` needs that did not produce its output, or None."""
    needs = {"mesh": "reconstruct" if spec.kind == "volume" else None, "scene": "mesh", "harness": "scene"}
    n = needs.get(name)
    while n is not None:
        st = stages.get(n, {}).get("status", "")
        if st.startswith("skipped"):
            return n
        n = needs.get(n)
    return None


def _version() -> str:
    try:
        from . import __version__

        return __version__
    except ImportError:  # pragma: no cover
        return "?"


# =========================================================================== the batch
def _write_summary(out: Path, meta: dict, records: list[dict]) -> None:
    from recon._json import dumps

    from ._outdir import atomic_write_bytes

    counts: dict[str, int] = {}
    for r in records:
        key = r["status"] or "not run"
        counts[key] = counts.get(key, 0) + 1
    skipped = sum(1 for r in records if str(r.get("action", "")).startswith("skipped"))
    doc = {**meta, "counts": counts, "skipped_complete": skipped, "cases": records}
    atomic_write_bytes(out / "batch.json", dumps(doc).encode())
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in SUMMARY_COLUMNS})
    atomic_write_bytes(out / "batch.csv", buf.getvalue().encode())


@contextlib.contextmanager
def _lock_out(out: Path):
    import fcntl

    f = open(out / ".batch.lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise InputError(f"--out {out}: another 'vascsim batch' is writing into this folder") from None
    try:
        f.write(str(os.getpid()))
        f.flush()
        yield
    finally:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


#: dask settings of the LocalCluster that :func:`run_batch` starts (see :func:`local_cluster`).
CLUSTER_CONFIG = {
    # memory is capped per case (RLIMIT_DATA); dask's terminate threshold stays as the backstop,
    # pausing or spilling would only stall a worker whose heap has not shrunk yet.
    "distributed.worker.memory.target": False,
    "distributed.worker.memory.spill": False,
    "distributed.worker.memory.pause": False,
    # a worker holds only the case it runs (the others wait at the scheduler), so a worker that dies
    # takes down one case; that case is retried once elsewhere (the death may not be its fault: the
    # OS out-of-memory killer, a node going away), a second death records it as failed
    "distributed.scheduler.worker-saturation": 1.0,
    "distributed.scheduler.allowed-failures": 1,
    # the statistical profiler costs about 6 % of a case's CPU time (tools/bench_batch.py) and is
    # only seen on a dashboard, which the batch does not start
    "distributed.worker.profile.enabled": False,
}


@contextlib.contextmanager
def local_cluster(workers: int, memory_limit=None):
    """A ``LocalCluster`` of ``workers`` single-threaded worker processes set up for batches
    (:data:`CLUSTER_CONFIG`), ``memory_limit`` per worker (bytes, a size string, or None for
    dask's "auto"); closed on exit."""
    import logging

    import dask
    from distributed import LocalCluster

    with dask.config.set(CLUSTER_CONFIG):
        cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                               memory_limit=memory_limit if memory_limit else "auto",
                               dashboard_address=None, silence_logs=logging.ERROR)
        try:
            yield cluster
        finally:
            cluster.close()


@contextlib.contextmanager
def _client(scheduler, workers, memory_limit):
    from distributed import Client

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as e:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({type(e).__name__}: {e})") from None
        try:
            n = len(client.scheduler_info().get("workers", {}))
            yield client, {"scheduler": scheduler, "workers": n, "cluster": "external"}
        finally:
            client.close()
        return
    with local_cluster(workers, memory_limit) as cluster:
        client = Client(cluster)
        try:
            yield client, {"scheduler": cluster.scheduler_address, "workers": workers, "cluster": "local",
                           "memory_limit_per_worker_mb": round(memory_limit / 2**20, 1) if memory_limit else None}
        finally:
            client.close()


def run_batch(manifest, out, *, scheduler: str | None = None, workers: int | None = None,
              memory_limit="4GB", force: bool = False, progress: bool = True, verify: str = "hash") -> dict:
    """Run every case of ``manifest`` (a path, or a list of :class:`CaseSpec`) into ``out``.

    Parameters
    ----------
    manifest : path or list of CaseSpec
    out : path of the batch folder (created; reused for resuming)
    scheduler : address of a running dask scheduler, or None for a LocalCluster here
    workers : LocalCluster worker processes (default: min(CPUs, cases))
    memory_limit : per worker (``"4GB"``, bytes, or None for dask's "auto"); with
        ``scheduler`` it caps each case below the workers' own limits
    force : redo complete cases too
    progress : tqdm bar for the whole batch on stderr (hidden when stderr is no terminal)
    verify : ``"hash"`` (sizes and SHA-256 of outputs) or ``"size"`` when checking completeness

    Returns
    -------
    dict : the content of ``out/batch.json`` (``cases`` holds the per-case rows).

    Raises
    ------
    InputError
        Bad manifest, unusable ``out`` or scheduler. KeyboardInterrupt propagates after
        the summary of what finished has been written.
    """
    from distributed import as_completed

    cases = list(manifest) if not isinstance(manifest, (str, os.PathLike)) else read_manifest(manifest)
    if verify not in ("hash", "size"):
        raise InputError(f"verify={verify!r}; expected 'hash' or 'size'")
    mem = parse_memory(memory_limit, "--memory-limit")
    if workers is not None and int(workers) < 1:
        raise InputError(f"--workers {workers}: expected at least 1")
    if workers is not None and scheduler:
        raise InputError(f"--workers {workers} with --scheduler {scheduler}: the workers are the scheduler's; "
                         "--workers sizes the LocalCluster started without --scheduler")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    n_workers = int(workers) if workers else max(1, min(len(cases), len(os.sched_getaffinity(0))
                                                        if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))
    meta = {"vascsim": _version(), "manifest": str(manifest) if isinstance(manifest, (str, os.PathLike)) else None,
            "out": str(out.resolve()), "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "finished": None,
            "interrupted": False, "force": bool(force), "verify": verify, "engine": None}
    records: dict[str, dict] = {}
    order = [c.name for c in cases]
    by_name = {c.name: c for c in cases}

    def rows():
        return [records.get(n) or {**{k: None for k in SUMMARY_COLUMNS}, "case": n, "status": None,
                                   "action": "not run (interrupted)" if meta["interrupted"] else "pending"}
                for n in order]

    t0 = time.perf_counter()
    with _lock_out(out), _client(scheduler, n_workers, None if scheduler else mem) as (client, engine):
        meta["engine"] = engine
        _write_summary(out, meta, rows())
        futs = {}
        token = uuid.uuid4().hex
        for i, c in enumerate(cases):
            # one task group ("vascsim-case") for all cases, so the scheduler queues them (root tasks)
            f = client.submit(run_case, c, str(out.resolve()), force=force, memory_limit=mem if scheduler else None,
                              verify=verify, key=f"vascsim-case-{token}-{i}", pure=False, priority=len(cases) - i)
            futs[f] = c.name
        bar = _bar(len(cases), progress)
        last_write = 0.0
        try:
            for fut in as_completed(list(futs)):
                name = futs[fut]
                try:
                    rec = fut.result()
                except Exception as e:  # noqa: BLE001 (worker died, cancelled, ...)
                    rec = _client_side_error(by_name[name], out, e)
                records[name] = rec
                bar.update(1)
                bar.set_postfix_str(_counts_text(records.values()), refresh=False)
                if time.perf_counter() - last_write > 1.0:
                    _write_summary(out, meta, rows())
                    last_write = time.perf_counter()
        except KeyboardInterrupt:
            meta["interrupted"] = True
            client.cancel(list(futs))
            raise
        finally:
            bar.close()
            meta["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
            meta["seconds"] = round(time.perf_counter() - t0, 3)
            ran = [r for r in records.values() if r.get("action") == "ran"]
            meta["cases_ran"] = len(ran)
            meta["cases_per_minute"] = round(60.0 * len(ran) / meta["seconds"], 3) if meta["seconds"] > 0 else None
            _write_summary(out, meta, rows())
    return json.loads((out / "batch.json").read_text(encoding="utf-8"))


def _counts_text(records) -> str:
    ok = err = skip = 0
    for r in records:
        if str(r.get("action", "")).startswith("skipped"):
            skip += 1
        elif r.get("status") == "error":
            err += 1
        else:
            ok += 1
    return f"ok={ok} error={err} skipped={skip}"


def _bar(total, progress):
    from tqdm import tqdm

    return tqdm(total=total, desc="vascsim batch", unit="case", file=sys.stderr, dynamic_ncols=True,
                disable=None if progress else True)  # None: shown only on a terminal


def _client_side_error(spec: CaseSpec, out: Path, e: Exception) -> dict:
    """Row (and ``error.txt``) for a case whose task itself failed (its worker died, ...)."""
    from ._outdir import staged_output_dir

    kind = type(e).__name__
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    if kind == "KilledWorker":
        msg = f"the worker process died each time it ran this case ({msg})"
    status = {"case": spec.name, "status": "error", "error_type": kind, "error": f"{kind}: {msg}",
              "stages": {}, "quality": {}, "spec": spec.to_dict()}
    try:
        _remove_stale(out, spec.name)
        with staged_output_dir(out / spec.name, force=True) as tmp:
            Path(tmp, "error.txt").write_text(
                status["error"] + "\n\n" + "".join(traceback.format_exception(type(e), e, e.__traceback__)),
                encoding="utf-8")
            _write_json(Path(tmp) / "status.json", status)
    except OSError:
        pass
    return _record(spec, status, "ran")
