"""The scan-to-graph pipeline of paper §2.1, ending with the smooth surface of §2.2.

``reconstruct(volume, params)`` runs

1. ``clean``      morphological cleaning (off by default)           :mod:`recon.clean`
2. ``enhance``    flux-based anisotropic diffusion                    :mod:`recon.enhance`
3. ``levelset``   threshold-initialised level set; S0 by marching cubes :mod:`recon.levelset`
4. ``skeleton``   homotopic thinning in distance order                :mod:`recon.skeleton`
5. ``centerline`` branches/joints/ends, pruning (leaves; short parallel pairs), gaps,
                  smoothing                                           :mod:`recon.centerline`
6. ``radius``     circles grown in the cross-section planes (on the level set's
                  partial-volume coverage, so walls are placed between voxels) :mod:`recon.radius`
7. ``orient``     flow directions from a root                         :mod:`recon.orientation`
8. ``mesh``       :func:`recon.mesh.mesh_graph` (optional)

and reports, per stage, the wall and CPU seconds (CPU: all threads of the process),
the process's peak resident memory during the stage and the stage's own counts. Parameters are one frozen dataclass per stage,
defaults from §3.1, loadable from TOML::

    [enhance]
    steps = 4
    [levelset]
    iterations = 1000
    vessel_mean = 2300.0
    vessel_sd = 750.0
    [centerline]
    min_leaf_mm = 5.0
    [mesh.tiling]   # passed to recon.mesh.MeshParams
"""

from __future__ import annotations

import os
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from .centerline import (CenterlineParams, collapse_bubbles, connect_gaps, drop_small_components, extend_open_ends,
                         prune_leaves, skeleton_to_graph, smooth_branches)
from .clean import CleanParams
from .enhance import EnhanceParams
from .errors import InputError, MeshError, VolumeError
from .graph import VascularGraph
from .levelset import LevelSetParams
from ._params import check_param_types
from .radius import RadiusParams, coverage_from_phi
from .skeleton import SkeletonParams
from .volume import Volume, validate_volume

__all__ = ["ReconstructParams", "ReconstructResult", "MeshStageError", "reconstruct", "STAGES", "PAPER_VOXEL_MM"]

#: In-plane voxel of the paper's CTA (mm), the scale its §3.1 lengths were set for
#: (``--length-scale voxel`` scales them by the smallest voxel / this).
PAPER_VOXEL_MM = 0.6

STAGES = ("clean", "enhance", "levelset", "isosurface", "skeleton", "centerline", "radius", "orient", "mesh")


@dataclass(frozen=True)
class ReconstructParams:
    """All parameters of :func:`reconstruct`.

    Attributes
    ----------
    clean, enhance, levelset, skeleton, centerline, radius
        One frozen dataclass per stage (see each module).
    root_mm : (3,) float or None
        Physical point (mm, LPS) near the root of the flow; None = the free end of largest radius.
    reverse : tuple of int
        Branch ids whose direction is flipped after the automatic orientation.
    mesh_levels : int or None
        Catmull-Clark levels of the surface; None skips meshing.
    mesh : dict
        Parameters for :meth:`recon.mesh.MeshParams.from_dict` (``sections``, ``tiling``).
    device : str
        Warp device of the parallel stages (``"auto"``, ``"cpu"``, ``"cuda[:N]"``); the
        thinning runs where ``skeleton.device`` says (the CPU by default).
    seeds_mm : tuple of (3,) float
        Seed points (mm, LPS, the output frame): only the vessels connected to a seed are kept,
        and the level set starts from theirs; empty (default) keeps everything.
    units : str
        Length unit of the volume's header (``um``, ``mm``, ``cm``, ``m``; default ``mm``): the
        volume is converted to millimetres first, and every output is in mm.
    """

    clean: CleanParams = field(default_factory=CleanParams)
    enhance: EnhanceParams = field(default_factory=EnhanceParams)
    levelset: LevelSetParams = field(default_factory=LevelSetParams)
    skeleton: SkeletonParams = field(default_factory=SkeletonParams)
    centerline: CenterlineParams = field(default_factory=CenterlineParams)
    radius: RadiusParams = field(default_factory=RadiusParams)
    root_mm: tuple | None = None
    reverse: tuple = ()
    mesh_levels: int | None = 2
    mesh: dict = field(default_factory=dict)
    device: str = "auto"
    seeds_mm: tuple = ()
    units: str = "mm"

    def __post_init__(self):
        from .mesh import MeshParams
        from .units import to_mm_factor

        def number(v):
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))

        if self.root_mm is not None:
            r = tuple(self.root_mm) if isinstance(self.root_mm, (list, tuple, np.ndarray)) else ()
            if len(r) != 3 or not all(number(v) and np.isfinite(v) for v in r):
                raise InputError(f"root_mm={self.root_mm!r}: expected three finite coordinates (mm)")
            object.__setattr__(self, "root_mm", tuple(float(v) for v in r))
        seeds = self.seeds_mm
        if isinstance(seeds, np.ndarray):
            seeds = seeds.tolist()
        if not isinstance(seeds, (list, tuple)):
            raise InputError(f"seeds_mm={self.seeds_mm!r}: expected a list of points [x, y, z] (mm)")
        if len(seeds) == 3 and all(number(v) for v in seeds):
            seeds = [seeds]  # one point given bare
        out = []
        for s in seeds:
            s = tuple(s) if isinstance(s, (list, tuple, np.ndarray)) else ()
            if len(s) != 3 or not all(number(v) and np.isfinite(v) for v in s):
                raise InputError(f"seeds_mm={self.seeds_mm!r}: expected points of three finite coordinates (mm)")
            out.append(tuple(float(v) for v in s))
        object.__setattr__(self, "seeds_mm", tuple(out))
        if not isinstance(self.units, str):
            raise InputError(f"units={self.units!r}: expected one of um, mm, cm, m")
        to_mm_factor(self.units)
        object.__setattr__(self, "units", self.units.strip().lower())
        rev = tuple(self.reverse) if isinstance(self.reverse, (list, tuple, np.ndarray)) else None
        if rev is None or not all(isinstance(b, (int, np.integer)) and not isinstance(b, (bool, np.bool_))
                                  for b in rev):
            raise InputError(f"reverse={self.reverse!r}: expected a list of branch ids (integers)")
        object.__setattr__(self, "reverse", tuple(int(b) for b in rev))
        if self.mesh_levels is not None and not (isinstance(self.mesh_levels, (int, np.integer))
                                                 and not isinstance(self.mesh_levels, (bool, np.bool_))
                                                 and 0 <= self.mesh_levels <= 6):
            raise InputError(f"mesh_levels={self.mesh_levels!r}: expected an integer 0..6 or None")
        if self.mesh_levels is not None:
            object.__setattr__(self, "mesh_levels", int(self.mesh_levels))
        if not isinstance(self.device, str):
            raise InputError(f"device={self.device!r}: expected a string (auto, cpu, cuda, cuda:N)")
        if not isinstance(self.mesh, dict):
            raise InputError(f"mesh={self.mesh!r}: expected a table of mesh parameters ([mesh.sections], "
                             "[mesh.tiling])")
        MeshParams.from_dict(self.mesh)  # bad mesh keys or values fail here, before any computation
        # one device for every parallel stage (the sequential thinning keeps its own, the CPU)
        for name in ("enhance", "levelset", "radius"):
            sub = getattr(self, name)
            if sub.device != self.device:
                object.__setattr__(self, name, replace(sub, device=self.device))

    _SECTIONS = {"clean": CleanParams, "enhance": EnhanceParams, "levelset": LevelSetParams,
                 "skeleton": SkeletonParams, "centerline": CenterlineParams, "radius": RadiusParams}

    @classmethod
    def from_dict(cls, d: dict) -> "ReconstructParams":
        """From nested dicts (a TOML document); unknown sections or keys raise :class:`InputError`."""
        d = dict(d or {})
        kw = {}
        for name, dc in cls._SECTIONS.items():
            sub = d.pop(name, None)
            if sub is None:
                continue
            if not isinstance(sub, dict):
                raise InputError(f"[{name}] must be a table of parameters, got {sub!r}")
            names = {f.name for f in fields(dc)}
            bad = sorted(set(sub) - names)
            if bad:
                raise InputError(f"[{name}]: unknown parameter(s) {bad}; expected some of {sorted(names)}")
            try:
                kw[name] = dc(**check_param_types(dc, sub, name))
            except TypeError as e:
                raise InputError(f"[{name}]: {e}") from None
        for key in ("root_mm", "reverse", "mesh_levels", "mesh", "device", "seeds_mm", "units"):
            if key in d:
                kw[key] = d.pop(key)
        if d:
            raise InputError(f"unknown parameter section(s) {sorted(d)}; expected some of "
                             f"{sorted(cls._SECTIONS) + ['root_mm', 'reverse', 'mesh_levels', 'mesh', 'device', 'seeds_mm', 'units']}")
        return cls(**kw)

    @classmethod
    def from_toml(cls, path) -> "ReconstructParams":
        try:
            with open(path, "rb") as f:
                d = tomllib.load(f)
        except FileNotFoundError:
            raise InputError(f"--config {path}: no such file") from None
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise InputError(f"--config {path}: cannot read parameters ({e})") from None
        return cls.from_dict(d)

    def scaled_lengths(self, factor: float) -> "ReconstructParams":
        """The same parameters for data whose length unit is ``factor`` times smaller.

        Every length (``*_mm`` fields, the Gaussian SDs, pruning/gap lengths, radius range,
        the curvature weight, which is a length times a speed; the mesh's ``*_mm`` parameters,
        ``[mesh.sections]`` ``beta_mm`` and ``min_spacing_mm``) is multiplied by
        ``factor``, the diffusion contrast (intensity per length) divided by it. Use it
        for volumes whose spacing is not in millimetres or much finer than CTA, e.g.
        ``params.scaled_lengths(spacing / 0.6)`` keeps the paper's settings per voxel.
        """
        f = float(factor)
        if not f > 0:
            raise InputError(f"scaled_lengths(factor={factor!r}): expected > 0")

        def sc(v):
            return None if v is None else v * f

        e = replace(self.enhance, sd_mm=self.enhance.sd_mm * f,
                    contrast=None if self.enhance.contrast is None else self.enhance.contrast / f)
        ls = replace(self.levelset, curvature_weight_mm=self.levelset.curvature_weight_mm * f,
                     edge_sd_mm=self.levelset.edge_sd_mm * f, keep_loops_mm=self.levelset.keep_loops_mm * f)
        c = self.centerline
        c = replace(c, min_leaf_mm=c.min_leaf_mm * f, max_gap_mm=c.max_gap_mm * f, tangent_mm=c.tangent_mm * f,
                    min_component_mm=c.min_component_mm * f,
                    smooth_sd_mm=sc(c.smooth_sd_mm), sample_mm=sc(c.sample_mm))
        r = self.radius
        r = replace(r, gradient_sd_mm=r.gradient_sd_mm * f, min_mm=r.min_mm * f, max_mm=r.max_mm * f)
        return replace(self, enhance=e, levelset=ls, centerline=c, radius=r, mesh=_scaled_mesh(self.mesh, f))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["root_mm"] = list(self.root_mm) if self.root_mm is not None else None
        d["reverse"] = list(self.reverse)
        d["seeds_mm"] = [list(s) for s in self.seeds_mm]
        return d


def _scaled_mesh(mesh: dict, f: float) -> dict:
    """The ``mesh`` table with every length of the mesh parameters (the ``*_mm`` fields of
    ``[mesh.sections]`` and ``[mesh.tiling]``, defaults included) multiplied by ``f``."""
    from .mesh import MeshParams

    mp = MeshParams.from_dict(mesh)
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in (mesh or {}).items()}
    for key, obj in (("sections", mp.tiling.sections), ("tiling", mp.tiling)):
        sc = {fl.name: getattr(obj, fl.name) * f for fl in fields(obj) if fl.name.endswith("_mm")}
        if sc:
            out[key] = {**out.get(key, {}), **sc}
    return out


class MeshStageError(MeshError):
    """The mesh stage failed after the graph was reconstructed.

    ``result`` is the :class:`ReconstructResult` without a surface (``surface`` None), its
    report saying why (``report["mesh_error"]``, ``report["stages"]["mesh"]["ok"]`` False),
    so that the graph and the iso-surface need not be computed again.
    """

    def __init__(self, message: str, result: "ReconstructResult"):
        super().__init__(message)
        self.result = result


@dataclass
class ReconstructResult:
    """Everything :func:`reconstruct` produced.

    Attributes
    ----------
    graph : VascularGraph
        Directed centerline graph, physical mm (LPS).
    isosurface_vertices : (n, 3) float64, mm
    isosurface_faces : (t, 3) int64
        S0, the marching-cubes surface of the level set's zero level (outward).
    phi : (nz, ny, nx) float32, mm
        Level-set function (negative inside).
    surface : recon.mesh.VesselSurface or None
        The smooth surface when meshing ran.
    report : dict
        Parameters, per-stage seconds / peak memory / counts, graph summary.
    """

    graph: VascularGraph
    isosurface_vertices: np.ndarray
    isosurface_faces: np.ndarray
    phi: np.ndarray
    surface: object
    report: dict

    def write(self, out_dir, *, picture: bool = True) -> None:
        """Write what ``vascsim reconstruct`` writes into the existing folder ``out_dir``:
        ``isosurface.stl`` (S0), the smooth surface's files when there is one
        (:func:`recon.mesh.write_mesh_outputs`: ``base.obj``, ``surface_L*.obj``, ``surface.stl``,
        ``mesh_report.json``, ``surface.png`` with ``picture``), ``graph.json``, ``report.json``."""
        from pathlib import Path

        from ._files import atomic_write_text
        from ._json import dumps
        from .graph_io import write_graph_json
        from .polymesh import PolyMesh, write_stl

        out = Path(out_dir)
        write_stl(PolyMesh.from_faces(self.isosurface_vertices, self.isosurface_faces), out / "isosurface.stl")
        if self.surface is not None:
            from .mesh import write_mesh_outputs

            write_mesh_outputs(self.surface, out, picture=picture)
        write_graph_json(self.graph, out / "graph.json")
        atomic_write_text(out / "report.json", dumps(self.report))

    def save(self, out_dir, *, picture: bool = True, force: bool = False):
        """:meth:`write` into ``out_dir`` whole or not at all (a staged folder moved into place)."""
        from ._files import staged_output_dir

        with staged_output_dir(out_dir, force=force) as tmp:
            self.write(tmp, picture=picture)
        return out_dir


# --------------------------------------------------------------------------- memory
from ._memory import peak_rss_mb as _peak_rss_mb  # noqa: E402
from ._memory import reset_peak as _reset_peak  # noqa: E402


class _Stages:
    """Times each stage and records the process's peak RSS while it ran."""

    def __init__(self, progress):
        self.report: dict = {}
        self.progress = progress

    def run(self, name, fn, *args, **kwargs):
        cb = self.progress(name) if self.progress is not None else None
        _reset_peak()
        t0 = time.perf_counter()
        c0 = time.process_time()
        try:
            out = fn(*args, **({**kwargs, "progress": cb} if cb is not None and "progress" in kwargs else kwargs))
        finally:
            if cb is not None and hasattr(cb, "close"):
                cb.close()
            # also when the stage failed (a mesh error keeps the rest of the report)
            self.report[name] = {"seconds": round(time.perf_counter() - t0, 3),
                                 "cpu_seconds": round(time.process_time() - c0, 3), "peak_rss_mb": _peak_rss_mb()}
        return out


def _init_warp_quietly() -> None:
    """Initialise Warp with its native start-up notices kept off stderr.

    Without a CUDA driver Warp's C++ core prints a warning to file descriptor 2 at
    initialisation, whatever ``warp.config.quiet`` says; the CLI's errors must stay one line.
    """
    from ._warp import get_warp
    from .volume import _quiet_stderr

    with _quiet_stderr():
        get_warp()


def _nothing_segmented(msg: str, params=None, spacing_zyx=None):
    return VolumeError(f"nothing was segmented: {msg}{_scale_hint(params, spacing_zyx)}")


def _scale_hint(params, spacing_zyx) -> str:
    """A hint when the length parameters are far coarser than the voxel (the paper set them for
    0.6 mm CTA: centerline.min_leaf_mm = 5 mm is about 8 voxels there, 125 at VascuSynth's 0.04)."""
    if params is None or spacing_zyx is None:
        return ""
    vox = float(np.min(spacing_zyx))
    ratio = params.centerline.min_leaf_mm / vox
    if not ratio > 40.0:
        return ""
    return (f"; the voxel is {vox:g} mm, so centerline.min_leaf_mm={params.centerline.min_leaf_mm:g} mm is "
            f"{ratio:.0f} voxels: for data finer than CTA, or not in millimetres, pass --length-scale voxel "
            "(ReconstructParams.scaled_lengths)")


# --------------------------------------------------------------------------- pipeline
def reconstruct(volume: Volume, params: ReconstructParams = ReconstructParams(), *, progress=None
                ) -> ReconstructResult:
    """Volume in, directed vascular graph (and surfaces) out.

    Parameters
    ----------
    volume : Volume
        The scan (validated here: 3-D, finite, not constant).
    params : ReconstructParams
    progress : callable(stage name) -> callable(done, total) or None, optional
        Factory of per-stage progress callbacks (the CLI passes tqdm bars).

    Returns
    -------
    ReconstructResult

    Raises
    ------
    VolumeError
        Bad volume, or nothing segmented (no voxel inside the level set, or no
        centerline longer than the pruning length).
    """
    from .clean import clean
    from .enhance import enhance
    from .levelset import segment_levelset, zero_level_surface
    from .orientation import orient_graph, reverse_branches
    from .radius import estimate_radii
    from .skeleton import skeletonize

    t_all = time.perf_counter()
    validate_volume(volume)
    p = params
    volume = volume.in_mm(p.units)
    if p.root_mm is not None:
        _check_root_in_volume(volume, p.root_mm)
    for s in p.seeds_mm:
        _check_root_in_volume(volume, s, what="seed", margin_mm=float(volume.spacing.max()), units=p.units)
    _init_warp_quietly()
    h = volume.spacing_zyx
    image = np.asarray(volume.array, dtype=np.float32)
    st = _Stages(progress)
    counts = {"shape_zyx": list(volume.shape), "spacing_xyz_mm": volume.spacing.tolist(),
              "voxels": int(np.prod(volume.shape)), "source": volume.source}
    if getattr(volume, "metadata", None):
        # which DICOM series was read, a direction that was orthonormalised (recon.volume)
        counts["volume_metadata"] = volume.metadata
    stage_info = {}

    keep = None
    if p.clean.enabled:
        image, keep, info = st.run("clean", clean, image, h, p.clean)
        stage_info["clean"] = info
    diffused = None
    if p.enhance.enabled and p.enhance.steps > 0:
        raw = image
        image, info = st.run("enhance", enhance, image, h, p.enhance, progress=None)
        stage_info["enhance"] = info
        if p.levelset.thin_vessel_sd and info.get("roi_fraction", 1.0) < 1.0:
            diffused = image != raw  # its noise is lower than the data's (see segment_levelset)
        del raw
    seeds_zyx = volume.physical_to_zyx(np.asarray(p.seeds_mm, float).reshape(-1, 3)) if p.seeds_mm else None
    ls = st.run("levelset", segment_levelset, image, h, p.levelset, statistics_mask=keep, noise_region=diffused,
                seeds_zyx=seeds_zyx, seed_names=[f"seed={','.join(f'{v:g}' for v in s)} (mm, LPS)" for s in p.seeds_mm],
                progress=None)
    del keep, diffused
    stage_info["levelset"] = ls.report
    del image
    mask = ls.phi < 0
    n_inside = int(np.count_nonzero(mask))
    counts["inside_voxels"] = n_inside
    if n_inside == 0:
        raise _nothing_segmented(f"the level set left no voxel inside (vessel intensity m={ls.vessel_mean:g}, "
                                 f"sigma={ls.vessel_sd:g}, threshold={ls.init_threshold:g})", p, h)
    verts, faces = st.run("isosurface", zero_level_surface, ls.phi, volume)
    stage_info["isosurface"] = {"vertices": int(len(verts)), "triangles": int(len(faces))}

    skel, dist, info = st.run("skeleton", skeletonize, mask, spacing_zyx=h, params=p.skeleton, progress=None)
    stage_info["skeleton"] = info
    counts["skeleton_voxels"] = info["skeleton_voxels"]

    def centerline_stage():
        c = p.centerline
        g = skeleton_to_graph(skel, dist, volume)
        raw = g.summary()
        n_pruned = prune_leaves(g, min_leaf_mm=c.min_leaf_mm)
        n_bubbles = collapse_bubbles(g, max_mm=c.min_leaf_mm)
        if n_bubbles:
            n_pruned += prune_leaves(g, min_leaf_mm=c.min_leaf_mm)
        n_joined = connect_gaps(g, max_gap_mm=c.max_gap_mm, max_angle_deg=c.max_gap_angle_deg,
                                tangent_mm=c.tangent_mm)
        if n_joined:
            n_pruned += prune_leaves(g, min_leaf_mm=c.min_leaf_mm)
        n_fragments = drop_small_components(g, min_mm=c.min_component_mm)
        if not g.branches:
            raise _nothing_segmented(f"no centerline is longer than centerline.min_leaf_mm={c.min_leaf_mm:g} mm "
                                     f"({raw['branches']} skeleton branches, all pruned)", p, h)
        step = c.sample_mm if c.sample_mm is not None else 0.5 * float(h.min())
        n_ext = extend_open_ends(g, mask, volume, tangent_mm=c.tangent_mm, step_mm=step) if c.extend_ends else 0
        sd = c.smooth_sd_mm if c.smooth_sd_mm is not None else float(h.max())
        smooth_branches(g, sd_mm=sd, sample_mm=step)
        g.attrs.pop("node_kind", None)
        g.attrs.pop("isolated_voxels", None)
        return g, {"raw": raw, "pruned_branches": n_pruned, "bubbles_collapsed": n_bubbles, "gap_joins": n_joined, "extended_ends": n_ext,
                   "fragment_branches_dropped": n_fragments,
                   "smooth_sd_mm": sd, "sample_mm": step}

    g, info = st.run("centerline", centerline_stage)
    stage_info["centerline"] = info
    del skel
    g = st.run("radius", estimate_radii, g, coverage_from_phi(ls.phi, h), volume, p.radius)
    fallback = sum(int(b.attrs.pop("radius_fallback", 0)) for b in g.branches.values())
    rr = np.concatenate([b.radii for b in g.branches.values()])
    stage_info["radius"] = {"points": int(len(rr)), "fallback_points": fallback,
                            "radius_mm_min_median_max": [round(float(v), 4) for v in
                                                         (rr.min(), np.median(rr), rr.max())]}

    def orient_stage():
        og, rep = orient_graph(g, root_point=p.root_mm)
        if p.reverse:
            og = reverse_branches(og, p.reverse)
            rep["reversed_by_request"] = list(p.reverse)
        return og.validate(), rep

    g, info = st.run("orient", orient_stage)
    stage_info["orient"] = info
    for b in g.branches.values():
        b.attrs.setdefault("name", f"branch{b.id}")
    g.attrs["source"] = volume.source
    g.attrs["coordinates"] = "ITK/LPS physical mm"

    surface = None
    mesh_error = None
    if p.mesh_levels is not None:
        from .mesh import MeshParams, mesh_graph

        mp = MeshParams.from_dict(p.mesh) if p.mesh else MeshParams()
        try:
            surface = st.run("mesh", mesh_graph, g, levels=p.mesh_levels, params=mp)
            stage_info["mesh"] = {"ok": surface.report.get("ok"), "levels": p.mesh_levels}
        except MeshError as e:  # the graph and S0 are kept (MeshStageError below)
            mesh_error = str(e)
            stage_info["mesh"] = {"ok": False, "levels": p.mesh_levels, "error": mesh_error}
    for k, v in stage_info.items():
        st.report.setdefault(k, {}).update({kk: vv for kk, vv in v.items() if kk not in ("seconds",)})
        if "seconds" in v:
            st.report[k]["seconds_inner"] = v["seconds"]
    report = {
        "params": p.to_dict(),
        "stages": st.report,
        "counts": counts,
        "graph": g.summary(),
        "seconds_total": round(time.perf_counter() - t_all, 3),
        "peak_rss_mb": max((s.get("peak_rss_mb") or 0) for s in st.report.values()) if st.report else None,
        "threads": os.environ.get("VASCSIM_THREADS") or None,
    }
    report["warnings"] = _plausibility_warnings(report)
    if mesh_error is not None:
        report["mesh_error"] = mesh_error
        raise MeshStageError(f"the mesh stage failed: {mesh_error}",
                             ReconstructResult(g, verts, faces, ls.phi, None, report))
    return ReconstructResult(g, verts, faces, ls.phi, surface, report)


ROOT_MARGIN_MM = 20.0  # a root may lie this far outside the scanned box (an inlet at its border)


def _check_root_in_volume(volume: Volume, root, *, what: str = "root", margin_mm: float = ROOT_MARGIN_MM,
                          units: str = "mm") -> None:
    """Refuse, before any work, a root point (ITK/LPS mm) farther than ``ROOT_MARGIN_MM`` outside
    the volume's box, saying when ``(-x, -y, z)`` (the point read as RAS) is inside it. The
    orientation stage checks the distance to the centerlines (``recon.orientation``)."""
    n = np.asarray(volume.shape[::-1], float) - 1.0          # (x, y, z) index extent
    h = np.asarray(volume.spacing, float)

    def outside(pt) -> float:
        idx = volume.physical_to_index(np.asarray(pt, float))
        over = np.maximum(0.0, np.maximum(-idx, idx - n)) * h   # mm past the box, per index axis
        return float(np.linalg.norm(over))

    d = outside(root)
    if d <= margin_mm:
        return
    pt = ",".join(f"{v:g}" for v in root)
    msg = (f"{what}={pt}: the point is {d:.4g} mm outside the scanned volume (coordinates are ITK/LPS mm, "
           f"as the volume's header places its voxels)")
    q = np.asarray(root, float) * np.array([-1.0, -1.0, 1.0])
    if outside(q) <= margin_mm:
        msg += f"; it looks like RAS coordinates (3D Slicer): in LPS, --{what}={','.join(f'{v:g}' for v in q)}"
    else:
        from .units import to_mm_factor

        f = to_mm_factor(units)
        q = np.asarray(root, float) * f
        if f != 1.0 and outside(q) <= margin_mm:
            msg += (f"; it looks like {units}, the header's unit: points are in mm (the output frame), "
                    f"--{what}={','.join(f'{v:g}' for v in q)}")
    raise InputError(msg)


MAX_INSIDE_FRACTION = 0.05  # vessels rarely fill more of a scan


def _plausibility_warnings(report: dict) -> list[str]:
    """Short lines on results that are possible but rarely right (``report["warnings"]``)."""
    ls = report["stages"].get("levelset", {})
    # what the intensity statistics left out (padding, bone in a CT: recon.levelset)
    out = list(ls.get("statistics_notes") or [])
    if ls.get("converged") is False:
        out.append(f"the level set did not converge in {ls.get('iterations')} iterations "
                   "(raise levelset.iterations, or check the vessel intensity statistics)")
    c = report["counts"]
    frac = c.get("inside_voxels", 0) / max(c.get("voxels", 1), 1)
    if frac > MAX_INSIDE_FRACTION:
        out.append(f"{100 * frac:.1f} % of the volume's voxels are inside the segmentation (vessels rarely fill "
                   f"more than {100 * MAX_INSIDE_FRACTION:g} %): check the intensity statistics (bone, padding, "
                   "an inverted or non-angiographic image) or crop the volume")
    gs = report["graph"]
    lim = max(10.0, 0.2 * gs["branches"])
    if gs["cycles"] > lim:
        out.append(f"the graph has {gs['cycles']} independent cycles for {gs['branches']} branches (more than "
                   f"{lim:g}): touching vessels or noise merged into loops")
    return out
