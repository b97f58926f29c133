"""CathSim's low_tort phantom through our own chain: its lumen as a scan, reconstructed, as our scene.

CathSim ships the phantom as a wall *shell* (``visual.stl``: the wall's outer and inner surfaces,
86 components, open at the vessel ends; metres) and 556 V-HACD hulls of it; no centreline. To
compare the two ways of walling one vessel (``tools/bench_scene.py --same-vessel``), this makes a
CTA-like volume of the shell's lumen and runs ``recon.reconstruct`` and ``scenes.build`` on it:

1. the shell's faces that look into the lumen: a ray along a face's outward normal (out of the
   wall) meets the shell again within 40 mm (inner surface: across the lumen) or not (outer);
2. the generalized winding number of those faces, turned to face out of the lumen
   (``igl.fast_winding_number``, robust to the open ends and the mesh's flaws), is ~1 in the
   lumen; above 0.5 on a 0.5 mm grid, opened by a 2 mm ball (the rims of the open ends), largest
   component;
3. lumen 2850 / background 60 (the phantom scan's units, ``recon.phantom.ScanParams``), Gaussian
   PSF of 0.7 mm FWHM and noise of sd 250, then ``recon.reconstruct`` with the root at CathSim's
   wire entry (the origin);
4. ``scenes.build.build_scene`` with the bench's wire and options (MJCF only).

    python tools/cathsim_phantom.py OUT_DIR      # writes OUT_DIR/graph.json and OUT_DIR/scene/
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
VISUAL = DATA / "cathsim-low-tort" / "meshes" / "low_tort" / "visual.stl"


def lumen_mask(visual=VISUAL, spacing_mm: float = 0.5, across_mm: float = 40.0):
    """The phantom's lumen on a grid: ``(mask (nx, ny, nz) bool, origin (3,) mm, spacing mm)``."""
    import igl
    import trimesh
    from scipy import ndimage as ndi

    shell = trimesh.load(str(visual))
    shell.apply_scale(1e3)                                   # metres -> mm
    main = max(shell.split(only_watertight=False), key=lambda c: len(c.faces))
    c, n = main.triangles_center, main.face_normals
    o = c + 0.05 * n
    loc, ray, _ = main.ray.intersects_location(o, n, multiple_hits=False)
    hit = np.full(len(c), np.inf)
    hit[ray] = np.linalg.norm(loc - o[ray], axis=1)
    inner = main.faces[hit < across_mm][:, ::-1]             # facing out of the lumen
    V = np.asarray(main.vertices)
    lo, hi = V.min(0) - 2.0, V.max(0) + 2.0
    axes = [np.arange(lo[i], hi[i], spacing_mm) for i in range(3)]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    W = igl.fast_winding_number(V, np.ascontiguousarray(inner), X).reshape([len(a) for a in axes])
    k = int(round(2.0 / spacing_mm))
    ball = np.linalg.norm(np.mgrid[-k:k + 1, -k:k + 1, -k:k + 1], axis=0) <= k
    mask = ndi.binary_opening(W > 0.5, structure=ball)
    lab, _ = ndi.label(mask)
    mask = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    return mask, lo, spacing_mm


def reconstruct_phantom(out: Path, *, seed: int = 0) -> Path:
    """``out/graph.json``: our reconstruction of the phantom's lumen (root at the origin)."""
    from dataclasses import replace

    from scipy import ndimage as ndi

    from recon.graph_io import write_graph_json
    from recon.reconstruct import ReconstructParams, reconstruct
    from recon.volume import Volume

    out.mkdir(parents=True, exist_ok=True)
    mask, lo, h = lumen_mask()
    img = np.where(mask, 2850.0, 60.0).astype(np.float32)
    img = ndi.gaussian_filter(img, 0.7 / 2.355 / h)
    img += np.random.default_rng(seed).normal(0.0, 250.0, img.shape).astype(np.float32)
    vol = Volume(np.ascontiguousarray(img.transpose(2, 1, 0)), spacing=(h, h, h), origin=lo,
                 source="CathSim low_tort lumen")
    res = reconstruct(vol, replace(ReconstructParams(), root_mm=(0.0, 0.0, 0.0)))
    write_graph_json(res.graph, out / "graph.json")
    return out / "graph.json"


def build_phantom_scene(out: Path, wire, options) -> Path:
    """Our scene of the reconstructed phantom (``out/scene/scene.xml``), reconstructing first if needed."""
    from recon.graph_io import read_graph
    from recon.mesh import mesh_graph
    from scenes.build import SceneParams, build_scene

    gj = out / "graph.json"
    if not gj.is_file():
        reconstruct_phantom(out)
    g = read_graph(gj)
    d = out / "scene"
    d.mkdir(parents=True, exist_ok=True)
    build_scene(g, mesh_graph(g, levels=2), d, formats=("mjcf",), wire=wire,
                params=SceneParams(options=options, push_steps=10))
    return d / "scene.xml"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    if not VISUAL.is_file():
        print(f"cathsim_phantom: {VISUAL} is missing", file=sys.stderr)
        return 2
    from scenes.guidewire import wire_preset
    from scenes.mjcf import SceneOptions

    t0 = time.perf_counter()
    xml = build_phantom_scene(Path(argv[0]), wire_preset("0.035"), SceneOptions())
    print(f"cathsim_phantom: {xml} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
