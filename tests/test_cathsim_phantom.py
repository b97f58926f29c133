"""A peer's vessel through the whole chain: CathSim's low_tort phantom (``../shared/data``).

CathSim ships a wall shell mesh (open at the vessel ends, 86 components, non-manifold) and 556
V-HACD hulls, no centreline. ``tools/cathsim_phantom.py`` takes the shell's lumen as a scan,
reconstructs it with ``recon.reconstruct`` and builds our scene of it. Truth used here:

* CathSim's own hulls are its wall: the lumen we extract must lie outside them;
* the lumen's cross-section area in planes across the descending aorta gives its radius (an
  equal-area circle), which the reconstructed branch there must carry;
* CathSim's wire enters at the origin along +y: the reconstruction's root (the inlet) is there;
* the scene's own checks: no wall gap an instrument passes, the pushed wire stays inside.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.heavy   # (module: a shared fixture of tens of seconds)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def phantom(shared_data, tmp_path_factory):
    if not (shared_data / "cathsim-low-tort" / "meshes" / "low_tort" / "visual.stl").is_file():
        pytest.skip("CathSim's phantom is absent")
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import cathsim_phantom as cp
    finally:
        sys.path.remove(str(ROOT / "tools"))
    mask, lo, h = cp.lumen_mask()
    out = tmp_path_factory.mktemp("cathsim_phantom")
    from scenes.guidewire import wire_preset
    from scenes.mjcf import SceneOptions

    xml = cp.build_phantom_scene(out, wire_preset("0.035"), SceneOptions())
    return dict(mask=mask, lo=lo, h=h, out=out, xml=xml)


def _hull_planes(shared_data):
    import trimesh

    hulls = []
    for f in sorted((shared_data / "cathsim-low-tort" / "meshes" / "low_tort").glob("hull_*.stl")):
        m = trimesh.load(str(f))
        m.apply_scale(1e3)
        c = trimesh.convex.convex_hull(m.vertices)
        hulls.append((c.bounds, c.face_normals, np.einsum("ij,ij->i", c.face_normals, c.triangles_center)))
    return hulls


def test_lumen_lies_outside_cathsims_wall_hulls(phantom, shared_data):
    """The extracted lumen is the space the hulls leave free, up to a rind: V-HACD's hulls reach
    past the wall's inner surface by up to ~2 mm (measured: 10 % of the lumen's voxels, at a median
    depth of 0.5 mm, 399 of the 556 hulls), and none of them reaches the lumen's core."""
    from scipy import ndimage as ndi

    mask, lo, h = phantom["mask"], phantom["lo"], phantom["h"]
    idx = np.argwhere(mask)
    X = lo + h * idx
    assert mask.sum() * h ** 3 > 1e5               # a lumen of over 100 cm^3 (an aortic arch)
    inside = np.zeros(len(X), bool)
    for (blo, bhi), n, d in _hull_planes(shared_data):
        sel = np.flatnonzero(np.all((X >= blo) & (X <= bhi), axis=1))
        if len(sel):
            inside[sel[np.all(X[sel] @ n.T <= d + 1e-9, axis=1)]] = True
    depth = ndi.distance_transform_edt(mask)[tuple(idx[inside].T)] * h   # from the lumen's boundary
    assert inside.mean() < 0.2 and np.percentile(depth, 99) < 2.0 and depth.max() < 3.0


def test_reconstruction_of_the_phantom(phantom):
    from recon.graph_io import read_graph

    g = read_graph(phantom["out"] / "graph.json")
    deg = g.degrees()
    ends = [n for n, k in deg.items() if k == 1]
    assert len(ends) >= 4 and g.summary()["cycles"] == 0 and g.summary()["components"] == 1
    # the root at CathSim's wire entry (the origin), within the first centimetre of the vessel
    rep = json.loads((phantom["xml"].parent / "scene_report.json").read_text())
    assert np.linalg.norm(rep["inlet"]["point_mm"]) < 15.0
    # the descending aorta's radius against the lumen's equal-area circle, in planes y = const
    mask, lo, h = phantom["mask"], phantom["lo"], phantom["h"]
    b = g.branches[rep["inlet"]["branch"]]
    checked = 0
    for y in (30.0, 45.0, 60.0):
        i = np.argmin(np.abs(b.points[:, 1] - y))
        t = b.points[min(i + 2, len(b.points) - 1)] - b.points[max(i - 2, 0)]
        t /= np.linalg.norm(t)
        if abs(t[1]) < 0.95:         # the plane y = const must cut the branch across
            continue
        j = int(round((b.points[i, 1] - lo[1]) / h))
        sl = mask[:, j, :]
        # the component of the slice around the centreline point
        from scipy import ndimage as ndi

        lab, _ = ndi.label(sl)
        ci = np.round((b.points[i, [0, 2]] - lo[[0, 2]]) / h).astype(int)
        area = np.count_nonzero(lab == lab[ci[0], ci[1]]) * h * h * abs(t[1])
        r_area = np.sqrt(area / np.pi)
        assert b.radii[i] == pytest.approx(r_area, rel=0.12), (y, b.radii[i], r_area)
        checked += 1
    assert checked >= 2


def test_scene_of_the_phantom(phantom):
    import mujoco

    rep = json.loads((phantom["xml"].parent / "scene_report.json").read_text())
    w = rep["walls"]
    assert w["gap_below_instrument"] and w["gap_max_mm"] < 0.5 * rep["wire"]["outer_diameter_mm"]
    assert rep["push"]["inside"] and rep["push"]["stable"]
    m = mujoco.MjModel.from_xml_path(str(phantom["xml"]))
    assert m.nv == 160 and m.ngeom > w["count"]
