"""Intensity statistics of the level set on scans laid out unlike the ones we test with:
padding around the field of view, and bone brighter than the contrast in a CT."""

import numpy as np
import pytest

from recon.levelset import (BONE_HU, _padding_value, _statistics_sample, _vessel_statistics,
                            estimate_vessel_statistics)


def _tube_scan(shape=(40, 64, 64), *, background=100.0, vessel=1000.0, noise=40.0, radius=6.0, seed=0):
    """Noisy background with a bright tube along z (MRA-like units: magnitudes, never below 0)."""
    rng = np.random.default_rng(seed)
    z, y, x = np.indices(shape)
    inside = (y - shape[1] / 2) ** 2 + (x - shape[2] / 2) ** 2 <= radius ** 2
    return np.abs(np.where(inside, vessel, background) + rng.normal(0, noise, shape))


def test_zero_padding_is_left_out_of_the_statistics():
    """A scan padded with zeros (87 % of the voxels, as a resampled or reformatted scan's empty
    border) has the statistics of the scan itself; the notes say so."""
    a = _tube_scan()
    padded = np.pad(a, ((30, 30), (50, 50), (50, 50)), constant_values=0.0)
    assert np.mean(padded == 0) > 0.8
    ref = estimate_vessel_statistics(a)
    got = estimate_vessel_statistics(padded)
    np.testing.assert_allclose(got, ref, rtol=0.03)
    sample, pad, _share = _statistics_sample(padded)
    assert pad == 0.0 and not np.any(sample == 0.0)
    # CT's out-of-field value around a round field of view is padding too
    ct = a - 1100.0
    yy, xx = np.indices(ct.shape[1:])
    fov = (yy - 32) ** 2 + (xx - 32) ** 2 <= 30 ** 2
    ct[:, ~fov] = -3024.0
    assert _padding_value(ct, ct.reshape(-1).astype(float)) == -3024.0


def test_zeros_that_are_measurements_are_kept():
    """Noise clipped at the data type's minimum (uint8 zeros scattered over the volume) and the
    exact background of a noise-free synthetic tree are data, not padding."""
    rng = np.random.default_rng(1)
    shape = (40, 64, 64)
    clipped = np.full(shape, 10.0)
    clipped[:, 26:38, 26:38] = 200.0
    clipped = np.clip(clipped + rng.normal(0, 30.0, shape), 0, 255).astype(np.uint8)
    assert np.mean(clipped == 0) > 0.2
    assert _padding_value(clipped, clipped.reshape(-1).astype(float)) is None
    tree = np.zeros((60, 60, 60))
    tree[:, 28:32, 28:32] = 200.0
    tree[30, :, 28:32] = 200.0
    tree += (rng.random(tree.shape) < 0.001) * 50.0
    assert _padding_value(tree, tree.reshape(-1)) is None
    # a binary mask: what is left after dropping the zeros would be constant
    mask = np.zeros((30, 30, 30))
    mask[5:25, 5:25, 5:25] = 1.0
    assert _padding_value(mask, mask.reshape(-1)) is None


def _ct_body(seed=0, *, bone=True):
    """A CT in HU: air around a body cylinder of soft tissue, an enhanced aorta and a spine."""
    rng = np.random.default_rng(seed)
    shape = (32, 96, 96)
    z, y, x = np.indices(shape)
    v = np.full(shape, -1000.0)
    body = (y - 48) ** 2 + (x - 48) ** 2 <= 40 ** 2
    v[body] = 40.0
    aorta = (y - 40) ** 2 + (x - 48) ** 2 <= 7 ** 2
    v[aorta] = 400.0
    if bone:
        spine = (y - 64) ** 2 + (x - 48) ** 2 <= 9 ** 2
        v[spine] = 1200.0
    return v + rng.normal(0, 15, shape), aorta


def test_bone_brighter_than_the_contrast_is_left_out_in_a_ct():
    """The spine (1200 HU) is the brightest class; the aorta (400 HU) is the vessel: the
    statistics leave the bone out and the threshold lies between tissue and contrast."""
    v, aorta = _ct_body()
    notes = []
    a, pad, _share = _statistics_sample(v)
    m, sd, t, _ = _vessel_statistics(a, 0.2, notes=notes)
    assert 40.0 < t < 400.0 and 250.0 < m < BONE_HU
    assert len(notes) == 1 and "bone" in notes[0]
    # the same CT without bone: the same vessel statistics, no note
    v2, _ = _ct_body(bone=False)
    notes2 = []
    m2, sd2, t2, _ = _vessel_statistics(_statistics_sample(v2)[0], 0.2, notes=notes2)
    assert notes2 == [] and t2 == pytest.approx(t, rel=0.15) and m2 == pytest.approx(m, rel=0.1)


def test_very_bright_contrast_is_not_taken_for_bone():
    """A phantom's tubes filled with dense contrast (2850 HU-like units in gel, with air): no
    class of enhanced blood lies below them, so they stay the vessels."""
    rng = np.random.default_rng(2)
    shape = (30, 80, 80)
    z, y, x = np.indices(shape)
    v = np.full(shape, -1000.0)
    v[:, 8:72, 8:72] = 60.0
    tube = (y - 40) ** 2 + (x - 40) ** 2 <= 5 ** 2
    v[tube] = 2850.0
    v += rng.normal(0, 250.0, shape)
    notes = []
    m, sd, t, _ = _vessel_statistics(_statistics_sample(v)[0], 0.2, notes=notes)
    assert notes == [] and t > 700.0


def test_segment_levelset_reports_the_notes():
    from recon.levelset import LevelSetParams, segment_levelset

    a = np.pad(_tube_scan(shape=(24, 40, 40), radius=5.0), 20, constant_values=0.0).astype(np.float32)
    res = segment_levelset(a, (1.0, 1.0, 1.0), LevelSetParams(iterations=60))
    assert any("padding value 0" in n for n in res.report["statistics_notes"])
    inside = res.phi < 0
    # the tube (radius 5 voxels) and not the background is inside
    assert 0.5 * np.pi * 25 * 24 < inside.sum() < 2.0 * np.pi * 25 * 24


def test_bone_is_not_segmented_and_masked_air_still_says_ct():
    """With the bone rule, the spine seeds no contour (it would keep its strong edge); a CT whose
    air outside the body was written as exactly -1024 (a padding value) is still read as HU."""
    from recon.levelset import LevelSetParams, segment_levelset

    v, aorta = _ct_body()
    z, y, x = np.indices(v.shape)
    spine = (y - 64) ** 2 + (x - 48) ** 2 <= 9 ** 2
    for name, img in (("air noisy", v), ("air -1024", np.where(v < -900, -1024.0, v))):
        res = segment_levelset(img.astype(np.float32), (1.0, 1.0, 1.0), LevelSetParams(iterations=200))
        inside = res.phi < 0
        assert inside[aorta].mean() > 0.9, name
        assert inside[spine].mean() < 0.05, name
        assert any("bone" in n for n in res.report["statistics_notes"]), name


def test_dense_contrast_beside_bone_is_not_cut():
    """Contrast at 900 HU (above the bone cut) beside a spine with a 1200 HU shell and a 250 HU
    marrow: the class below 700 HU is the bone's own marrow and blurred edges, next to the bone,
    so the rule does not fire and the vessels keep their statistics."""
    from scipy import ndimage as ndi

    rng = np.random.default_rng(3)
    shape = (32, 96, 96)
    z, y, x = np.indices(shape)
    v = np.full(shape, -1000.0)
    v[(y - 48) ** 2 + (x - 48) ** 2 <= 40 ** 2] = 40.0
    v[(y - 40) ** 2 + (x - 48) ** 2 <= 7 ** 2] = 900.0
    r2 = (y - 66) ** 2 + (x - 48) ** 2
    v[r2 <= 10 ** 2] = 1200.0
    v[r2 <= 7 ** 2] = 250.0
    v = ndi.gaussian_filter(v, 1.0) + rng.normal(0, 15, shape)
    notes = []
    m, sd, t, _ = _vessel_statistics(_statistics_sample(v)[0], 0.2, notes=notes, image=v)
    assert notes == [] and t > 300.0
