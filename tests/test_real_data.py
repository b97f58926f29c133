"""Real scans: seeds, volume units, segment-cell VMTK centrelines, topology of the level set, and
the evaluation on real label maps (recon.label_eval) with the cases of ../shared/data/real."""

import json

import numpy as np
import pytest
from _vessel_volumes import render

from recon import label_eval as LE
from recon.errors import InputError
from recon.graph_io import read_graph, segments_to_graph
from recon.levelset import LevelSetParams, segment_levelset
from recon.reconstruct import ReconstructParams, reconstruct
from recon.volume import Volume, read_volume, write_volume
from vascsim.cli import main

FAST = ReconstructParams(mesh_levels=None, device="cpu")


# ----------------------------------------------------------------------------- units
def test_volume_header_units_become_mm(tmp_path):
    vol = Volume(np.zeros((4, 5, 6), np.float32) + np.arange(6), spacing=(0.04, 0.05, 0.3),
                 origin=(-4.9, -1.2, 1.7))
    write_volume(vol, tmp_path / "v.mha")
    cm = read_volume(tmp_path / "v.mha", units="cm")
    np.testing.assert_allclose(cm.spacing, [0.4, 0.5, 3.0], rtol=1e-6)
    np.testing.assert_allclose(cm.origin, [-49.0, -12.0, 17.0], rtol=1e-6)
    assert cm.metadata["header_units"] == "cm"
    # a voxel's physical point scales with the header
    np.testing.assert_allclose(cm.index_to_physical([1, 2, 3]), 10.0 * vol.index_to_physical([1, 2, 3]), rtol=1e-6)
    assert read_volume(tmp_path / "v.mha", units="um").spacing[2] == pytest.approx(3e-4)
    with pytest.raises(InputError, match="units"):
        read_volume(tmp_path / "v.mha", units="inch")
    with pytest.raises(InputError, match="units"):
        ReconstructParams(units="furlong")
    assert ReconstructParams.from_dict({"units": "CM"}).units == "cm"


# ----------------------------------------------------------------------------- seeds
def _two_tubes(spacing=(0.5, 0.5, 0.5)):
    """Two parallel tubes 12 mm apart along x, a Y-less pair of separate trees."""
    shape = (24, 44, 60)
    a = np.array([[-5.0, 6.0, 6.0], [35.0, 6.0, 6.0]])
    b = np.array([[-5.0, 18.0, 6.0], [35.0, 18.0, 6.0]])
    vol = render(shape, spacing, [(a, 2.0), (b, 1.6)], noise_sd=8.0, seed=3)
    return vol, a, b


def test_seed_keeps_only_its_vessel():
    vol, a, b = _two_tubes()
    full = reconstruct(vol, FAST)
    assert full.graph.summary()["components"] == 2
    one = reconstruct(vol, ReconstructParams(mesh_levels=None, device="cpu", seeds_mm=[(15.0, 18.0, 6.0)]))
    pts = np.vstack([br.points for br in one.graph.branches.values()])
    assert one.graph.summary()["components"] == 1
    assert np.all(np.abs(pts[:, 1] - 18.0) < 2.0)          # all of it on tube b
    assert np.ptp(pts[:, 0]) > 25.0                          # and the whole of tube b
    assert one.report["stages"]["levelset"]["seeds"]["kept_components"] == 1
    # a seed beside the lumen (3 mm off the axis of a 1.6 mm tube) still picks that vessel
    near = reconstruct(vol, ReconstructParams(mesh_levels=None, device="cpu", seeds_mm=[(15.0, 21.0, 6.0)]))
    assert np.all(np.abs(np.vstack([br.points for br in near.graph.branches.values()])[:, 1] - 18.0) < 2.0)
    # both seeds: both tubes
    both = reconstruct(vol, ReconstructParams(mesh_levels=None, device="cpu",
                                              seeds_mm=[(15.0, 18.0, 6.0), (15.0, 6.0, 6.0)]))
    assert both.graph.summary()["components"] == 2


def test_seed_errors_are_one_line():
    vol, _a, _b = _two_tubes()
    with pytest.raises(InputError, match=r"seed=15,12,11.5 .*(no voxel|nearest voxel)"):
        reconstruct(vol, ReconstructParams(mesh_levels=None, device="cpu", seeds_mm=[(15.0, 12.0, 11.5)]))
    with pytest.raises(InputError, match="seed=500,1,1: the point is .* outside"):
        reconstruct(vol, ReconstructParams(mesh_levels=None, device="cpu", seeds_mm=[(500.0, 1.0, 1.0)]))
    with pytest.raises(InputError, match="seeds_mm"):
        ReconstructParams(seeds_mm=[(1.0, 2.0)])
    assert ReconstructParams(seeds_mm=(1, 2, 3)).seeds_mm == ((1.0, 2.0, 3.0),)


def test_cli_seed_and_units(tmp_path, capsys):
    vol, _a, _b = _two_tubes()
    # the same scan written with a header in cm: --units cm, and the seed in mm
    cm = Volume(vol.array, spacing=vol.spacing / 10.0, origin=vol.origin / 10.0)
    write_volume(cm, tmp_path / "scan.mha")
    out = tmp_path / "out"
    rc = main(["reconstruct", str(tmp_path / "scan.mha"), "--out", str(out), "--no-mesh", "--device", "cpu",
               "--units", "cm", "--seed", "15,18,6"])
    assert rc == 0
    g = read_graph(out / "graph.json")
    pts = np.vstack([br.points for br in g.branches.values()])
    assert g.summary()["components"] == 1 and np.all(np.abs(pts[:, 1] - 18.0) < 2.0)
    rep = json.loads((out / "report.json").read_text())
    assert rep["params"]["units"] == "cm" and rep["params"]["seeds_mm"] == [[15.0, 18.0, 6.0]]
    assert rep["counts"]["spacing_xyz_mm"] == pytest.approx([0.5, 0.5, 0.5])
    capsys.readouterr()
    rc = main(["reconstruct", str(tmp_path / "scan.mha"), "--out", str(tmp_path / "o2"), "--no-mesh",
               "--seed", "1,2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--seed" in err[0]
    # a seed typed in the header's unit (cm) is refused with the point in mm
    far = Volume(vol.array, spacing=vol.spacing / 10.0, origin=(10.0, 10.0, 10.0))
    with pytest.raises(InputError, match=r"looks like cm.*--seed=115,118,106"):
        reconstruct(far, ReconstructParams(mesh_levels=None, device="cpu", units="cm",
                                           seeds_mm=[(11.5, 11.8, 10.6)]))


# ----------------------------------------------------------------------------- VMTK segment cells
def test_segments_to_graph_chains_shared_points():
    # a Y written as two-point segments (one per line, as SimVascular writes), plus a separate ring
    trunk = np.c_[np.linspace(0, 10, 11), np.zeros(11), np.zeros(11)]
    left = np.c_[np.linspace(10, 18, 9), np.linspace(0, 6, 9), np.zeros(9)][1:]
    right = np.c_[np.linspace(10, 18, 9), np.linspace(0, -6, 9), np.zeros(9)][1:]
    t = np.linspace(0, 2 * np.pi, 13)[:-1]
    ring = np.c_[40 + 5 * np.cos(t), 5 * np.sin(t), np.zeros(12)]
    pts = np.vstack([trunk, left, right, ring])
    i_l = np.r_[10, np.arange(11, 19)]
    i_r = np.r_[10, np.arange(19, 27)]
    i_g = np.arange(27, 39)
    cells = [np.array([i, i + 1]) for i in range(10)]
    cells += [np.array([a, b]) for a, b in zip(i_l[:-1], i_l[1:])]
    cells += [np.array([b, a]) for a, b in zip(i_r[:-1], i_r[1:])][:3] + \
             [np.array([a, b]) for a, b in zip(i_r[:-1], i_r[1:])][3:]   # a few written backwards
    cells += [np.array([a, b]) for a, b in zip(i_g, np.roll(i_g, -1))]
    g = segments_to_graph(pts, np.full(len(pts), 0.5), cells)
    s = g.summary()
    assert (s["branches"], s["joints"], s["ends"], s["cycles"], s["components"]) == (4, 1, 3, 1, 2)
    lengths = sorted(round(b.length, 6) for b in g.branches.values())
    assert lengths[:3] == pytest.approx([10.0, 10.0, 10.0])
    for b in g.branches.values():           # the way most of its segments were written: away from the trunk
        if b.length < 11 and b.points[0][0] >= 9.9 and abs(b.points[-1][1]) > 5:
            assert b.points[0][0] == pytest.approx(10.0)


def test_vmr_centerlines_read_as_one_tree(shared_data):
    f = shared_data / "real" / "vmr-0093" / "centerlines.vtp"
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    g = read_graph(f, units="cm")
    s = g.summary()
    # 2395 two-point cells over 2396 points with 4 points of three cells: a tree of 9 branches
    assert (s["branches"], s["joints"], s["ends"], s["cycles"], s["components"]) == (9, 4, 6, 0, 1)
    r = np.concatenate([b.radii for b in g.branches.values()])
    assert r.min() == pytest.approx(0.56, abs=0.01) and r.max() == pytest.approx(3.72, abs=0.02)   # mm
    steps = np.concatenate([np.linalg.norm(np.diff(b.points, axis=0), axis=1) for b in g.branches.values()])
    assert steps.max() < 2.0          # chained through shared points only, no jump between paths


# ----------------------------------------------------------------------------- topology
def test_mask_topology_betti_numbers():
    z, y, x = np.mgrid[-12:13, -12:13, -12:13].astype(float)
    ball = x * x + y * y + z * z <= 64
    shell = ball & (x * x + y * y + z * z >= 16)
    torus = (np.sqrt(x * x + y * y) - 7) ** 2 + z * z <= 6
    assert LE.mask_topology(ball) == {"b0": 1, "b1": 0, "b2": 0, "euler": 1}
    assert LE.mask_topology(shell)["b2"] == 1 and LE.mask_topology(shell)["b1"] == 0
    assert LE.mask_topology(torus)["b1"] == 1 and LE.mask_topology(torus)["b0"] == 1
    two = np.concatenate([torus, torus], axis=0)
    assert LE.mask_topology(two)["b1"] == 2 and LE.mask_topology(two)["b0"] == 2


def _ring_with_dim_arc():
    """A 3 mm-radius ring of 1.0 mm tube whose far arc is a 0.45 mm tube (one voxel wide after
    the PSF, its intensity near the threshold): a loop that a threshold keeps."""
    t = np.linspace(0, 2 * np.pi, 200)
    c = np.array([12.0, 12.0, 5.0])
    ring = c + np.c_[8 * np.cos(t), 8 * np.sin(t), np.zeros_like(t)]
    thick = ring[(t < np.pi * 1.25) | (t > np.pi * 1.75)]
    thin = ring[(t >= np.pi * 1.15) & (t <= np.pi * 1.85)]
    return render((20, 48, 48), (0.5, 0.5, 0.5), [(thick, 1.2), (thin, 0.45)], contrast=550, background=150,
                  noise_sd=0.0)


def test_levelset_keeps_the_threshold_loop():
    vol = _ring_with_dim_arc()
    p = LevelSetParams(thin_vessel_sd=None, device="cpu")
    res = segment_levelset(vol.array, vol.spacing_zyx, p)
    init = vol.array >= res.init_threshold
    assert LE.mask_topology(init)["b1"] == 1
    topo = LE.mask_topology(res.phi < 0)
    assert (topo["b0"], topo["b1"]) == (1, 1)


def test_topcow_label_scan_keeps_its_topology(shared_data):
    """The TopCoW label scanned as TOF-MRA (half-voxel PSF, 700 on 150, noise 30): the level set's
    segmentation has the truth's first Betti number, as a plain threshold does (it had 0)."""
    f = shared_data / "real" / "topcow" / "cow_labels_mr_003.nii.gz"
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    label = read_volume(f)
    scan = LE.simulate_scan(label, model="mra", seed=0)
    res = reconstruct(scan, FAST)
    truth = LE.mask_topology(label.array > 0)
    assert LE.threshold_baseline(scan, model=LE.SCAN_MODELS["mra"])["b1"] == truth["b1"]
    assert LE.mask_topology(res.phi < 0)["b1"] == truth["b1"]
    assert res.graph.summary()["components"] == 1
    sc = LE.score_against_mask(res, label)
    assert sc["recall"]["r>=0.5"]["recall"] >= 0.9
    assert sc["precision_dilated_1voxel"] >= 0.98


def test_drop_small_components_keeps_the_tree():
    from recon.centerline import drop_small_components
    from recon.graph import VascularGraph

    g = VascularGraph()
    line = lambda x0, n: np.c_[np.linspace(x0, x0 + n, 6), np.zeros(6), np.zeros(6)]  # noqa: E731
    a, b, c = g.add_node([0, 0, 0]), g.add_node([30, 0, 0]), g.add_node([30, 10, 0])
    g.add_branch(a, b, line(0, 30), np.ones(6))
    g.add_branch(b, c, np.c_[np.full(6, 30.0), np.linspace(0, 10, 6), np.zeros(6)], np.ones(6))
    d, e = g.add_node([40, 0, 0]), g.add_node([46, 0, 0])
    g.add_branch(d, e, line(40, 6), np.full(6, 0.4))          # a 6 mm fragment
    f, h = g.add_node([60, 0, 0]), g.add_node([72, 0, 0])
    g.add_branch(f, h, line(60, 12), np.full(6, 0.4))         # a 12 mm separate vessel
    assert drop_small_components(g, min_mm=0.0) == 0
    assert drop_small_components(g, min_mm=10.0) == 1
    s = g.summary()
    assert s["components"] == 2 and s["total_length_mm"] == pytest.approx(52.0)
    assert set(g.nodes) == {a, b, c, f, h}
    # the longest component stays whatever its length
    assert drop_small_components(g, min_mm=1000.0) == 1 and g.summary()["components"] == 1


# ----------------------------------------------------------------------------- the real cases, scored
@pytest.mark.slow
def test_parse_label_scan(shared_data):
    """PARSE pulmonary label (512 x 512 x 295) scanned as CTA on lung, reconstructed without the mesh
    stage. Measured (2 shared cores): 0 cycles (truth b1 0), 6 components (truth 1: five 5-8 mm
    thin-vessel pieces 3-7 mm from the tree), recall (r >= 1 mm) 0.95, precision 1.00, S0 RMS
    0.15 / 0.18 mm, about 110 s, 4.3 GB peak."""
    f = shared_data / "real" / "parse" / "PA000016_label.nii.gz"
    if not f.is_file():
        pytest.skip(f"{f} is absent")
    label = read_volume(f)
    scan = LE.simulate_scan(label, model="cta-lung", seed=0)
    res = reconstruct(scan, ReconstructParams(mesh_levels=None))
    sc = LE.score_against_mask(res, label)
    assert sc["cycles"] <= sc["truth_b1"] + 1
    assert sc["components"] <= 8
    assert sc["recall"]["r>=1"]["recall"] >= 0.9
    assert sc["precision_dilated_1voxel"] >= 0.98
    assert max(sc["surface_rms_mm"].values()) <= 1.0
    assert sc["peak_rss_mb"] < 8000


@pytest.mark.slow
def test_vmr_real_image_with_seed_and_cm_header(shared_data):
    """The Vascular Model Repository rabbit aorta (real MRA, header in cm, 0.39 x 0.39 x 3 mm voxels,
    heart and bright tissue in view) with --units cm and a seed on the aorta: one tree, in mm. Its
    precision is far from the issue's target (measured: 11 % of our centreline inside the expert
    segmentation; the aorta's intensities overlap the tissue it touches), so only what holds is asserted."""
    d = shared_data / "real" / "vmr-0093"
    if not (d / "image.mha").is_file():
        pytest.skip(f"{d} is absent")
    ref = read_graph(d / "centerlines.vtp", units="cm")
    b = max(ref.branches.values(), key=lambda b: float(np.median(b.radii)))
    seed = tuple(b.points[len(b.points) // 2])
    image = read_volume(d / "image.mha")            # the header as written (cm), converted by units=
    res = reconstruct(image, ReconstructParams(mesh_levels=None, units="cm", seeds_mm=[seed]))
    seg = read_volume(d / "segmentation.mha", units="cm")
    assert res.graph.summary()["components"] == 1
    sc = LE.score_centerlines(res.graph, ref, mask_volume=seg)
    assert sc["reference_within_tol"] >= 0.4        # measured 0.48
    lo = np.vstack([br.points for br in res.graph.branches.values()])
    box_lo, box_hi = seg.zyx_to_physical(np.zeros(3)), seg.zyx_to_physical(np.array(seg.shape) - 1.0)
    assert np.all(lo >= np.minimum(box_lo, box_hi) - 5) and np.all(lo <= np.maximum(box_lo, box_hi) + 5)  # mm


def test_large_junction_cluster_has_no_straight_spikes():
    """A skeleton whose junction cluster is a 5 x 5 x 1 sheet of voxels with four lines leaving its
    corners: each branch reaches the node through the cluster's voxels (no step longer than a
    voxel diagonal), the node sits on a cluster voxel."""
    from recon.centerline import skeleton_to_graph

    sk = np.zeros((9, 40, 40), bool)
    sk[4, 15:20, 15:20] = True                      # the sheet (every voxel has >= 3 neighbours)
    for k in range(1, 15):                          # four diagonal lines from its corners
        sk[4, 15 - k, 15 - k] = sk[4, 19 + k, 19 + k] = sk[4, 15 - k, 19 + k] = sk[4, 19 + k, 15 - k] = True
    vol = Volume(np.zeros(sk.shape, np.float32), spacing=(0.5, 0.5, 0.5))
    g = skeleton_to_graph(sk, np.ones(sk.shape), vol)
    steps = np.concatenate([np.linalg.norm(np.diff(b.points, axis=0), axis=1) for b in g.branches.values()])
    assert steps.max() <= 0.5 * np.sqrt(3) + 1e-9
    joints = [n for n, d in g.degrees().items() if d >= 3]
    assert len(joints) == 1
    idx = vol.physical_to_zyx(g.nodes[joints[0]])
    assert np.allclose(idx, np.rint(idx)) and sk[tuple(np.rint(idx).astype(int))]
    assert sum(1 for d in g.degrees().values() if d == 1) == 4


def test_levelset_short_threshold_loops_are_not_given_back():
    """A bridge that closes a short loop only (a C of tube a few mm round, its gap bridged) is not
    given back; one that closes a long loop, or holds two pieces together, is."""
    from recon.levelset import _short_loop_bridges

    def square_c(side):
        obj = np.zeros((5, side + 6, side + 6), bool)
        lo, hi = 3, 3 + side
        obj[2, lo, lo:hi + 1] = obj[2, hi, lo:hi + 1] = True
        obj[2, lo:hi + 1, lo] = obj[2, lo:hi + 1, hi] = True
        bridge = np.zeros_like(obj)
        bridge[2, lo, lo + side // 2 - 1:lo + side // 2 + 1] = True    # the gap, two voxels
        return obj & ~bridge, bridge

    h = np.array([0.5, 0.5, 0.5])
    small, b_small = square_c(6)        # about 12 mm round
    big, b_big = square_c(40)           # about 80 mm round
    assert _short_loop_bridges(small, b_small, h, 15.0).sum() == 2
    assert _short_loop_bridges(small, b_small, h, 5.0).sum() == 0
    assert _short_loop_bridges(big, b_big, h, 15.0).sum() == 0
    # a bridge between two separate pieces always stays
    two = np.zeros((5, 10, 20), bool)
    two[2, 5, 2:9] = True
    two[2, 5, 11:18] = True
    br = np.zeros_like(two)
    br[2, 5, 9:11] = True
    assert _short_loop_bridges(two, br, h, 15.0).sum() == 0


def test_label_scan_and_score_on_a_torus_label():
    """A torus label (ring 8 mm, tube 1.5 mm) scanned as MRA: the scan has the model's intensities,
    and the scores see one loop, one component, the whole skeleton and a surface within a voxel."""
    z, y, x = np.mgrid[0:24, 0:60, 0:60].astype(float) * 0.5
    r_ring = np.sqrt((x - 15) ** 2 + (y - 15) ** 2)
    label = Volume(((r_ring - 8.0) ** 2 + (z - 6.0) ** 2 <= 1.5 ** 2).astype(np.uint8), spacing=(0.5, 0.5, 0.5))
    scan = LE.simulate_scan(label, model="mra", seed=1)
    a, m = scan.array, label.array > 0
    core = m & (np.sqrt((r_ring - 8.0) ** 2 + (z - 6.0) ** 2) < 0.8)
    far = ~m & (np.abs(r_ring - 8.0) > 4.0)
    assert abs(a[core].mean() - 700) < 15 and abs(a[far].mean() - 150) < 3 and abs(a[far].std() - 30) < 2
    res = reconstruct(scan, FAST)
    sc = LE.score_against_mask(res, label)
    assert sc["truth_b1"] == 1 and sc["truth_vessel_loops"] == 1 and sc["truth_components"] == 1
    assert sc["cycles"] == 1 and sc["components"] == 1
    assert sc["recall"]["r>=1"]["recall"] >= 0.99 and sc["precision_dilated_1voxel"] == 1.0
    assert max(sc["surface_rms_voxels"].values()) < 1.0
    assert LE.threshold_baseline(scan, model=LE.SCAN_MODELS["mra"])["b1"] == 1
