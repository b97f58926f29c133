"""``vascsim reconstruct VOLUME --out DIR``: scan to directed vascular graph and surfaces (paper §2.1)."""

from __future__ import annotations

import json
import sys

NAME = "reconstruct"
HELP = ("segment a CTA/MRA volume (NIfTI, NRRD, MHA, DICOM folder, .npz) into a directed vascular graph, "
        "its level-set iso-surface S0 and the smooth surface")


def add_arguments(p):
    p.add_argument("volume", help="volume file (.nii, .nii.gz, .nrrd, .mha, .mhd, .npz) or DICOM series folder")
    p.add_argument("--out", required=True, help="output folder (refused if not empty, unless --force)")
    p.add_argument("--config", help="TOML file of stage parameters ([enhance], [levelset], [centerline], ...)")
    p.add_argument("--length-scale", metavar="F",
                   help="multiply every length parameter (the *_mm values, SDs, pruning and gap lengths, radius "
                        "range, the mesh's section lengths) by F, after --config: for data whose unit or voxel is "
                        "not CTA's; 'voxel' = the smallest spacing / 0.6 (the paper's settings per voxel)")
    p.add_argument("--levels", type=int, default=None,
                   help="Catmull-Clark levels of the smooth surface (default 2, or mesh_levels of --config)")
    p.add_argument("--no-mesh", action="store_true", help="stop after the graph (no smooth surface)")
    p.add_argument("--root", metavar="X,Y,Z",
                   help="physical point (mm, ITK/LPS) near the flow's root; default: the free end of largest radius")
    p.add_argument("--seed", metavar="X,Y,Z", action="append", default=None,
                   help="physical point (mm, ITK/LPS, the output frame) inside a vessel to keep; repeatable: only "
                        "the vessels connected to a seed are kept (the level set starts from theirs)")
    p.add_argument("--units", choices=("um", "mm", "cm", "m"), default=None,
                   help="length unit of the volume's header (default mm; Vascular Model Repository and SimVascular "
                        "data: cm); every output is in mm")
    p.add_argument("--reverse", metavar="IDS", help="comma-separated branch ids to reverse after orientation")
    p.add_argument("--device", default=None, help="Warp device: auto (default), cpu, cuda, cuda:N")
    p.add_argument("--no-picture", action="store_true", help="skip the PNG picture of the surface")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out folder")


def _floats(text: str, name: str, n: int):
    from recon.errors import InputError

    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise InputError(f"{name} {text!r}: expected {n} comma-separated numbers") from None
    if len(vals) != n or not all(v == v and abs(v) != float("inf") for v in vals):
        raise InputError(f"{name} {text!r}: expected {n} comma-separated finite numbers")
    return tuple(vals)


def _ints(text: str, name: str):
    from recon.errors import InputError

    try:
        return tuple(int(v) for v in text.replace(" ", "").split(",") if v != "")
    except ValueError:
        raise InputError(f"{name} {text!r}: expected comma-separated branch ids (integers)") from None


class _Bars:
    """One tqdm bar per stage on stderr, only when stderr is a terminal."""

    def __init__(self):
        self.enabled = sys.stderr.isatty()

    def __call__(self, stage: str):
        if not self.enabled:
            return None
        from tqdm import tqdm

        bar = tqdm(total=1, desc=f"{stage:>10s}", file=sys.stderr, leave=True, dynamic_ncols=True,
                   bar_format="{desc} {bar} {percentage:3.0f}% {elapsed}")

        class _CB:
            def __call__(self, done, total):
                bar.total = max(int(total), 1)
                bar.n = min(int(done), bar.total)
                bar.refresh()

            def close(self):
                bar.n = bar.total
                bar.refresh()
                bar.close()

        return _CB()


def run(args) -> int:
    from dataclasses import replace
    from pathlib import Path

    from recon.errors import InputError, VolumeError
    from recon.reconstruct import MeshStageError, ReconstructParams, reconstruct
    from recon.volume import read_volume

    from .._outdir import staged_output_dir
    from ..pipeline import reconstruct_params_for

    out = Path(args.out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not args.force)):
        # refuse before hours of work (staged_output_dir checks again)
        raise InputError(f"--out {out}: exists and is not an empty directory (use --force to replace it)")
    params = ReconstructParams.from_toml(args.config) if args.config else ReconstructParams()
    changes = {}
    if args.levels is not None:
        if not 0 <= args.levels <= 6:
            raise InputError(f"--levels {args.levels}: expected 0..6")
        changes["mesh_levels"] = args.levels
    if args.no_mesh:
        changes["mesh_levels"] = None
    if args.root:
        changes["root_mm"] = _floats(args.root, "--root", 3)
    if args.seed:
        changes["seeds_mm"] = tuple(_floats(t, "--seed", 3) for t in args.seed)
    if args.units:
        changes["units"] = args.units
    if args.reverse:
        changes["reverse"] = _ints(args.reverse, "--reverse")
    if args.device:
        changes["device"] = args.device
    if changes:
        params = replace(params, **changes)
    scale = None
    if args.length_scale:
        if args.length_scale.strip().lower() != "voxel":
            scale = _floats(args.length_scale, "--length-scale", 1)[0]
            params = params.scaled_lengths(scale)  # InputError unless > 0
    if not Path(args.volume).exists():     # before --out's folders are made (read_volume's words)
        raise VolumeError(f"{Path(args.volume)}: no such file or folder")
    # --out is refused (a file on its path, no permission) before the volume is read and segmented
    mesh_failed = None
    with staged_output_dir(out, force=args.force) as tmp:
        volume = read_volume(args.volume)
        if args.length_scale and scale is None:
            params = reconstruct_params_for(volume, params, length_scale="voxel")
        try:
            result = reconstruct(volume, params, progress=_Bars())
        except MeshStageError as e:  # keep the work: the --no-mesh outputs, the report saying why
            result, mesh_failed = e.result, str(e)
        result.write(tmp, picture=not args.no_picture)
    for w in result.report.get("warnings", []):
        print(f"vascsim {NAME}: warning: {w}", file=sys.stderr)
    print(json.dumps({"out": str(out), "graph": result.report["graph"],
                      "seconds_total": result.report["seconds_total"],
                      "seconds": {k: v["seconds"] for k, v in result.report["stages"].items() if "seconds" in v},
                      **({"mesh_error": result.report.get("mesh_error")} if mesh_failed else {})}), file=sys.stdout)
    if mesh_failed:
        print(f"vascsim {NAME}: internal error: {_one_line(mesh_failed)}; wrote {out} without a surface "
              "(graph.json, isosurface.stl, report.json): 'vascsim mesh' of its graph.json may retry it",
              file=sys.stderr)
        return 1
    return 0


def _one_line(text: str, limit: int = 400) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
