"""Manifests: the case rows (CSV or TOML), their parameters checked, and the cases they expand to."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from recon.errors import InputError
from recon.graph_io import GRAPH_SUFFIXES as _GRAPH_SUFFIXES
from recon.variants import VariantSpec
from recon.volume import READ_SUFFIXES as _VOLUME_SUFFIXES

#: Every stage of a case, in order; ``load`` and ``variant`` always run.
STAGES = ("load", "variant", "reconstruct", "mesh", "scene", "harness")
#: Stages a manifest row may choose (``stages`` column).
PIPELINE_STAGES = ("reconstruct", "mesh", "scene", "harness")

_USD_FORMATS = ("usd", "usdc", "usdz")
#: Steps of the harness check when a case does not say (1 s of simulated time at MuJoCo's 1 ms).
DEFAULT_HARNESS_STEPS = 1000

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
        if scene is not None:
            from scenes.build import SceneParams

            SceneParams.from_dict(scene)      # unknown keys and wrong types before any work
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
