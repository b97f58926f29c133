"""Benchmark of the scan-to-graph pipeline (issue 3) on a CTA-like volume made here.

    .venv/bin/python tools/bench_reconstruct.py                    # 512 x 512 x 300, paper defaults
    .venv/bin/python tools/bench_reconstruct.py --size 256,256,150 # smaller
    .venv/bin/python tools/bench_reconstruct.py --json out.json --device cuda

The volume: a body (ellipse of soft tissue, 40 HU, in air, -1000 HU) with a spine
(700 HU), an aorta-like trunk (radius 10 mm) and a random tree of about a hundred
curved branches down to 0.8 mm radius (contrast 350 HU), partial-volume rendering,
a Gaussian point-spread function and Gaussian noise of 15 HU; voxels of the paper's
CTA, 0.6 x 0.6 x 1.25 mm. The pipeline runs with the defaults of paper §3.1 (4
diffusion steps, up to 1000 level-set iterations; the level set stops earlier when
the contour no longer moves, as the paper's "or until it stops moving").

Peers, measured in the same run on the same volume:

* enhancement: SimpleITK ``CurvatureAnisotropicDiffusion`` (4 iterations at 95% of its
  stable time step, smallest spacing / 16, conductance 1; ITK is multi-threaded);
* level set: scikit-image ``morphological_geodesic_active_contour`` started from the same
  threshold mask on the inverse-gradient image; it is far slower than ours per step, so it
  runs ``--peer-iterations`` steps (default 10) and its figure for our iteration count is
  that time scaled (marked "projected");
* skeleton: ``skimage.morphology.skeletonize`` of our level-set mask.

For each stage: wall seconds, CPU seconds of the process (all threads; on a shared
machine wall > CPU means waiting for a core) and the process's peak resident memory
during the stage. Ratios are peer / ours.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


# --------------------------------------------------------------------------- volume
def _tree(rng, n_branches: int, extent_mm):
    """Random curved vessel tree: list of (points (n, 3) mm x y z, radius mm)."""
    ex, ey, ez = extent_mm
    tubes = []
    # aorta-like trunk along z, slightly curved
    zs = np.linspace(-5, ez + 5, 60)
    trunk = np.column_stack([0.5 * ex + 6 * np.sin(zs / 80), 0.45 * ey + 4 * np.cos(zs / 60), zs])
    tubes.append((trunk, 10.0))
    stack = [(trunk, 10.0)]
    while stack and len(tubes) < n_branches:
        parent, r = stack.pop(0)
        for _ in range(rng.integers(2, 4)):
            if len(tubes) >= n_branches:
                break
            k = rng.integers(len(parent) // 5, len(parent) - 1)
            start = parent[k]
            rc = max(0.8, r * rng.uniform(0.45, 0.75))
            d = rng.normal(size=3)
            d[2] *= 0.5
            d /= np.linalg.norm(d)
            length = rng.uniform(25, 70) * (rc / 3.0) ** 0.3
            pts = [start]
            for _s in range(40):
                d = d + 0.15 * rng.normal(size=3)
                d /= np.linalg.norm(d)
                pts.append(pts[-1] + d * length / 40)
            pts = np.array(pts)
            pts = np.clip(pts, [3, 3, -10], [ex - 3, ey - 3, ez + 10])
            tubes.append((pts, rc))
            if rc > 1.2:
                stack.append((pts, rc))
    return tubes


def cta_volume(size_xyz=(512, 512, 300), spacing=(0.6, 0.6, 1.25), seed=0, n_branches=110):
    """The CTA-like benchmark volume: (z, y, x) float32 HU, spacing (x, y, z) mm, tubes."""
    from scipy import ndimage as ndi
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    nx, ny, nz = size_xyz
    sx, sy, sz = spacing
    extent = (nx * sx, ny * sy, nz * sz)
    img = np.full((nz, ny, nx), -1000.0, np.float32)
    yy, xx = np.mgrid[:ny, :nx]
    body = ((xx * sx - extent[0] / 2) / (0.46 * extent[0])) ** 2 + ((yy * sy - extent[1] / 2) / (0.40 * extent[1])) ** 2 < 1
    spine = np.hypot(xx * sx - extent[0] / 2, yy * sy - 0.68 * extent[1]) < 14
    img[:, body] = 40.0
    img[:, spine] = 700.0
    cover = np.zeros(img.shape, np.float32)
    h = float(np.mean(spacing))
    for pts, r in _tree(rng, n_branches, extent):
        dense = [pts[0]]
        for a, b in zip(pts[:-1], pts[1:]):
            n = max(1, int(math.ceil(np.linalg.norm(b - a) / (0.25 * h))))
            dense += [a + (b - a) * (i / n) for i in range(1, n + 1)]
        dense = np.array(dense)
        lo = np.floor((dense.min(axis=0) - r - 2 * h) / spacing).astype(int)
        hi = np.ceil((dense.max(axis=0) + r + 2 * h) / spacing).astype(int) + 1
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, [nx, ny, nz])
        if np.any(hi <= lo):
            continue
        gx, gy, gz = (np.arange(lo[i], hi[i]) * spacing[i] for i in range(3))
        P = np.stack(np.meshgrid(gz, gy, gx, indexing="ij"), axis=-1).reshape(-1, 3)[:, ::-1]
        d, _ = cKDTree(dense).query(P, distance_upper_bound=r + 2 * h)
        c = np.clip(0.5 - (d - r) / h, 0, 1).astype(np.float32).reshape(hi[2] - lo[2], hi[1] - lo[1], hi[0] - lo[0])
        sl = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
        np.maximum(cover[sl], c, out=cover[sl])
    img += cover * (390.0 - img) * (img < 390)  # contrast vessels at 390 HU (350 above tissue)
    del cover
    img = ndi.gaussian_filter(img, 0.6, output=np.float32)
    img += rng.normal(0.0, 15.0, img.shape).astype(np.float32)
    return img, spacing


# --------------------------------------------------------------------------- measuring
def _reset_peak():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _peak_mb():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return float("nan")
    return float("nan")


class _Log:
    """Stage progress on stderr (which stage is running, and when it ended)."""

    def __call__(self, stage):
        t0 = time.perf_counter()
        print(f"[bench] {stage} ...", file=sys.stderr, flush=True)

        class _CB:
            def __call__(self, done, total):
                pass

            def close(self):
                print(f"[bench] {stage} done in {time.perf_counter() - t0:.1f} s (peak {_peak_mb():.0f} MB)",
                      file=sys.stderr, flush=True)

        return _CB()


def measure(fn, *args, **kw):
    _reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return out, {"seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0, "peak_mb": _peak_mb()}


# --------------------------------------------------------------------------- peers
def peer_diffusion(img, spacing):
    import SimpleITK as sitk

    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    im = sitk.GetImageFromArray(img)
    im.SetSpacing([float(v) for v in spacing])
    f = sitk.CurvatureAnisotropicDiffusionImageFilter()
    f.SetNumberOfIterations(4)
    # ITK's stability bound in 3-D: smallest spacing / 2^(N+1)
    f.SetTimeStep(0.95 * min(spacing) / 16.0)
    f.SetConductanceParameter(1.0)
    return sitk.GetArrayFromImage(f.Execute(im))


def peer_levelset(img, spacing_zyx, init_mask, iterations):
    from skimage.segmentation import inverse_gaussian_gradient, morphological_geodesic_active_contour

    g = inverse_gaussian_gradient(img.astype(np.float32), alpha=100.0, sigma=1.0)
    return morphological_geodesic_active_contour(g, iterations, init_level_set=init_mask.astype(np.int8),
                                                 smoothing=1, balloon=1, threshold="auto")


def peer_skeleton(mask):
    from skimage.morphology import skeletonize

    return skeletonize(mask)


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="512,512,300", help="volume size x,y,z in voxels (default 512,512,300)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto", help="Warp device for our stages (auto, cpu, cuda)")
    ap.add_argument("--peer-iterations", type=int, default=10,
                    help="steps of skimage's morphological GAC (projected to our iteration count)")
    ap.add_argument("--no-peers", action="store_true", help="time only our pipeline")
    ap.add_argument("--thin-vessel-sd", default=None,
                    help="levelset.thin_vessel_sd (noise SDs; 'none' turns the thin-vessel completion off)")
    ap.add_argument("--json", help="write all figures to this JSON file")
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.split(","))
    if len(size) != 3 or min(size) < 16:
        ap.error("--size must be three integers >= 16 (x,y,z)")

    from recon.reconstruct import ReconstructParams, reconstruct
    from recon.volume import Volume

    t0 = time.perf_counter()
    img, spacing = cta_volume(size, seed=args.seed)
    print(f"volume {size[0]}x{size[1]}x{size[2]} (x,y,z), spacing {spacing} mm, {img.nbytes / 2**20:.0f} MB float32, "
          f"made in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    vol = Volume(img, spacing=spacing, source="bench_reconstruct")
    params = ReconstructParams(mesh_levels=None, device=args.device)
    if args.thin_vessel_sd is not None:
        from dataclasses import replace

        k = None if str(args.thin_vessel_sd).lower() in ("none", "off", "0") else float(args.thin_vessel_sd)
        params = replace(params, levelset=replace(params.levelset, thin_vessel_sd=k))
    # warm the Warp kernels (compilation is cached on disk; not part of the timing)
    small = Volume(img[:32, :64, :64].copy(), spacing=spacing)
    try:
        reconstruct(small, params)
    except Exception:
        pass
    _reset_peak()
    base_mb = _peak_mb()
    t_all, c_all = time.perf_counter(), time.process_time()
    res = reconstruct(vol, params, progress=_Log())
    total = {"seconds": time.perf_counter() - t_all, "cpu_seconds": time.process_time() - c_all}
    st = res.report["stages"]
    ours = {k: {"seconds": v["seconds"], "cpu_seconds": v.get("cpu_seconds"), "peak_mb": v["peak_rss_mb"]}
            for k, v in st.items()}
    ours_peak = max(v["peak_mb"] for v in ours.values())
    figures = {"size_xyz": size, "spacing_mm": spacing, "device": st["levelset"].get("device"),
               "threads": os.environ.get("VASCSIM_THREADS") or os.cpu_count(),
               "ours": ours, "ours_total": {**total, "peak_mb": ours_peak, "process_baseline_mb": base_mb},
               "levelset_iterations": st["levelset"]["iterations"], "levelset_converged": st["levelset"]["converged"],
               "graph": res.report["graph"], "counts": res.report["counts"],
               "thin_vessels": {k: v for k, v in st["levelset"].items() if k.startswith("thin_vessel")},
               "thin_vessel_sd": params.levelset.thin_vessel_sd}
    peers = {}
    if not args.no_peers:
        from recon.enhance import enhance

        _, peers["enhance"] = measure(peer_diffusion, img, spacing)
        enh, _ = enhance(img, vol.spacing_zyx, params.enhance)
        init = enh >= st["levelset"]["init_threshold"]
        n = max(1, args.peer_iterations)
        _, m = measure(peer_levelset, enh, vol.spacing_zyx, init, n)
        it = max(1, st["levelset"]["iterations"])
        peers["levelset"] = {**m, "iterations_run": n, "projected_seconds": m["seconds"] * it / n,
                             "projected_cpu_seconds": m["cpu_seconds"] * it / n}
        del enh, init
        _, peers["skeleton"] = measure(peer_skeleton, res.phi < 0)
        figures["peers"] = peers
    # table
    rows = [("enhance", "SimpleITK CurvatureAnisotropicDiffusion x4"),
            ("levelset", "skimage morphological_geodesic_active_contour"),
            ("skeleton", "skimage.morphology.skeletonize")]
    print(f"\n| stage | ours wall s | ours CPU s | ours peak MB | peer | peer wall s | peer CPU s | peer peak MB | "
          f"ratio wall |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in ("clean", "enhance", "levelset", "isosurface", "skeleton", "centerline", "radius", "orient"):
        if name not in ours:
            continue
        o = ours[name]
        line = f"| {name} | {o['seconds']:.2f} | {o['cpu_seconds']:.2f} | {o['peak_mb']:.0f} |"
        peer = dict(rows).get(name)
        if peer and name in peers:
            p = peers[name]
            if name == "levelset":
                line += (f" {peer} ({p['iterations_run']} steps; projected to {it}) | {p['seconds']:.2f} "
                         f"(proj. {p['projected_seconds']:.0f}) | {p['cpu_seconds']:.2f} (proj. "
                         f"{p['projected_cpu_seconds']:.0f}) | {p['peak_mb']:.0f} | "
                         f"{p['projected_seconds'] / max(o['seconds'], 1e-9):.1f}x (projected) |")
            else:
                line += (f" {peer} | {p['seconds']:.2f} | {p['cpu_seconds']:.2f} | {p['peak_mb']:.0f} | "
                         f"{p['seconds'] / max(o['seconds'], 1e-9):.1f}x |")
        else:
            line += " | | | | |"
        print(line)
    print(f"| **total** | {total['seconds']:.2f} | {total['cpu_seconds']:.2f} | {ours_peak:.0f} | | | | | |")
    print(f"\nlevel set: {st['levelset']['iterations']} iterations (converged={st['levelset']['converged']}); "
          f"graph {json.dumps(res.report['graph'])}; inside voxels {res.report['counts']['inside_voxels']}; "
          f"device {figures['device']}")
    tv = figures["thin_vessels"]
    print(f"thin-vessel completion (thin_vessel_sd={params.levelset.thin_vessel_sd}): "
          f"{tv.get('thin_vessel_voxels', 0)} voxels added in {tv.get('thin_vessel_seconds', 0.0)} s "
          "(part of the level-set stage)")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
