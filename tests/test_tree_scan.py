"""A traced tree voxelised as a head CTA (recon.tree_scan, issue 20's whole-brain BraVa case):
the truth mask and its partial-volume occupancy, the scan, and the reconstruction's topology
against the mask's own Betti numbers."""

import numpy as np
import pytest

from recon import label_eval as LE
from recon.graph_io import read_swc_samples
from recon.reconstruct import ReconstructParams, reconstruct
from recon.tree_scan import HEAD_CTA_SPACING, scan_tree, score_tree, swc_subtree, voxelise_tree

FAST = ReconstructParams(mesh_levels=None, device="cpu")


def _y_tree(r_trunk=1.0, r_branch=0.3):
    """A trunk along x and two thin branches from its end (mm): 1 root, 1 junction."""
    xyz, rad, par = [], [], []
    for i in range(11):
        xyz.append((i * 1.0, 0.0, 0.0)); rad.append(r_trunk); par.append(i - 1)
    for sgn in (1, -1):
        prev = 10
        for k in range(1, 13):
            xyz.append((10 + k * 0.7, sgn * k * 0.6, 0.3 * k)); rad.append(r_branch); par.append(prev)
            prev = len(xyz) - 1
    return {"xyz": np.array(xyz, float), "radius": np.array(rad, float), "parent": np.array(par, np.int64)}


def test_voxelise_tree_truth_and_occupancy():
    """The grid is the head CTA's; the mask is one tree without loops even where the branches are
    thinner than a voxel (the axis voxels), and the occupancy integrates the lumen's volume."""
    t = voxelise_tree(_y_tree(), margin_mm=2.0)
    assert np.allclose(t.label.spacing, HEAD_CTA_SPACING) and t.trees == 1
    topo = LE.mask_topology(t.label.array > 0)
    assert topo["b0"] == 1 and topo["b1"] == 0
    vox = float(np.prod(t.label.spacing))
    vol = np.pi * 1.0 ** 2 * 10 + 2 / 3 * np.pi  # the trunk's cylinder and its end's half sphere, roughly
    branch = 2 * np.pi * 0.3 ** 2 * 12 * np.sqrt(0.7 ** 2 + 0.6 ** 2 + 0.3 ** 2)
    assert abs(t.occupancy.sum() * vox - (vol + branch)) < 0.15 * (vol + branch)
    assert t.occupancy.max() == 1.0 and t.occupancy.min() == 0.0
    scan = scan_tree(t, seed=1)
    far = t.occupancy == 0
    assert abs(float(scan.array[far].mean()) - 40.0) < 5.0 and scan.array.max() > 300.0


def test_subtree_keeps_downstream_samples():
    s = _y_tree()
    sub = swc_subtree(s, 11)  # the first thin branch
    assert len(sub["xyz"]) == 12 and sub["parent"][0] == -1 and np.all(sub["parent"][1:] == np.arange(11))


def test_brava_subtree_as_head_cta_has_no_extra_loop(shared_data):
    """A part of a BraVa tree (BH0005 downstream of row 79: 120 samples, 6 junctions, 26 x 54 x 57
    mm) voxelised and scanned as a head CTA: no cycle beyond the truth mask's b1 (2; ours 0), one
    component, the traced centreline of radius >= 0.6 mm found (0.94 of its length; 3 of its 4
    branches: the one missed is the 2.8 mm stub at the cut root)."""
    s = read_swc_samples(shared_data / "brava-trees" / "BH0005.swc")
    t = voxelise_tree(s, subtree_root=79)
    res = reconstruct(scan_tree(t, seed=0), FAST)
    sc = score_tree(res, t, surface=False)
    assert sc["truth_components"] == 1 and sc["true_trees"] == 1
    assert sc["cycles"] <= sc["truth_b1"], sc["cycles"]
    assert sc["components"] == 1
    assert sc["swc_recall"]["length_recall"] >= 0.9 and sc["swc_recall"]["branches_found"] >= 3
    assert sc["precision_dilated_1voxel"] >= 0.98


# bounds reached by tools/bench_real.py (docs/real_data.md): extra cycles, components, branch recall
POPULATION = {"BH0002": (5, 5, 0.89), "BH0004": (5, 2, 0.97), "BH0008": (5, 2, 0.99), "P1": (9, 1, 0.99)}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(POPULATION))
def test_brava_tree_population_as_head_cta(shared_data, name):
    """Whole-brain BraVa trees as head CTAs (bench_real's default sample and P1), at the bounds
    they reached; issue 20's target (0 extra cycles, one component, >= 90 % of the vessels of
    radius >= 0.6 mm) is missed, see docs/real_data.md."""
    f = (shared_data / "brava" / "P1_whole_brain_BraVa.swc" if name == "P1"
         else shared_data / "brava-trees" / f"{name}.swc")
    t = voxelise_tree(f)
    res = reconstruct(scan_tree(t, seed=0), ReconstructParams(mesh_levels=None))
    sc = score_tree(res, t, surface=False)
    extra, comps, recall = POPULATION[name]
    assert sc["truth_components"] == 1
    assert sc["extra_cycles"] <= extra, sc["cycles"]
    assert sc["components"] <= comps
    assert sc["swc_recall"]["branch_recall"] >= recall
