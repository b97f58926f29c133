"""Robustness of volume input and of the root point (sweep defects D6, D7, D9, D11)."""

import warnings

import numpy as np
import pytest
import SimpleITK as sitk

from recon.errors import InputError, VolumeError
from recon.graph import VascularGraph
from recon.orientation import choose_roots, orient_graph
from recon.volume import DIRECTION_REPAIR_TOL, Volume, read_volume, write_volume

# cosines of a 20 degree rotation about z, rounded to 3 decimals (as a hand-written .mhd has them)
ROUNDED = [[-0.94, 0.342, 0.0], [-0.342, -0.94, 0.0], [0.0, 0.0, 1.0]]


def _one_line(e) -> str:
    msg = str(e.value)
    assert msg and "\n" not in msg
    return msg


# ----------------------------------------------------------------------------- D6: root point
def _tube(g, p0, p1, r0, r1=None, n=30):
    a, b = g.add_node(p0), g.add_node(p1)
    g.add_branch(a, b, np.linspace(p0, p1, n), np.linspace(r0, r0 if r1 is None else r1, n))
    return a, b


def _two_tubes():
    """A long wide tube (LPS x from 60 to 160 at y = 80, radius 4 to 4.5) and a short thin one beside it."""
    g = VascularGraph()
    a, b = _tube(g, [60.0, 80.0, 10.0], [160.0, 80.0, 10.0], 4.0, 4.5)
    c, d = _tube(g, [110.0, 92.0, 10.0], [110.0, 100.0, 10.0], 0.5, n=8)
    return g.validate(), (a, b, c, d)


def test_root_far_from_every_centerline_is_refused():
    g, _ = _two_tubes()
    with pytest.raises(InputError) as e:
        orient_graph(g, root_point=[10000.0, 10000.0, 10000.0])
    msg = _one_line(e)
    assert "root=10000,10000,10000" in msg and "from the nearest vessel centerline" in msg
    assert "RAS" not in msg
    # the reach is 3 times the graph's largest radius (4.5 mm: 13.5 mm; an open end of a wide
    # vessel's centreline stops short of the opening): just beyond is refused, just within accepted
    with pytest.raises(InputError, match="13.5 mm expected"):
        choose_roots(g, [60.0, 80.0 - 14.0, 10.0])
    assert len(choose_roots(g, [60.0, 80.0 - 13.0, 10.0])) == 2


def test_root_in_ras_coordinates_suggests_the_lps_point():
    g, (a, *_rest) = _two_tubes()
    with pytest.raises(InputError) as e:
        orient_graph(g, root_point=[-61.0, -80.0, 10.0])  # node a given in RAS (x, y negated), 1 mm off
    msg = _one_line(e)
    assert "looks like RAS" in msg and "--root=61,80,10" in msg
    og, rep = orient_graph(g, root_point=[61.0, 80.0, 10.0])
    assert a in [r["node"] for r in rep["roots"]]


def test_root_mid_branch_roots_the_component_of_the_nearest_centerline():
    """The thin tube's node (110, 92) is nearer to (100, 81) than the wide tube's nodes, but the
    point lies in the wide tube's lumen: that tube is rerooted, at its nearer node a (its
    default root is the wider end b)."""
    g, (a, b, c, d) = _two_tubes()
    assert set(choose_roots(g).values()) & {a, b} == {b}
    roots = set(choose_roots(g, [100.0, 81.0, 10.0]).values())
    assert roots & {a, b} == {a} and roots & {c, d}
    # thin vessels only: 5 mm, not 3 radii (1.5 mm), is the reach
    thin = VascularGraph()
    c2, d2 = _tube(thin, [110.0, 92.0, 10.0], [110.0, 100.0, 10.0], 0.5, n=8)
    thin.validate()
    assert d2 in set(choose_roots(thin, [110.0, 100.0 + 4.5, 10.0]).values())
    with pytest.raises(InputError, match="5 mm expected"):
        choose_roots(thin, [110.0, 100.0 + 5.5, 10.0])


# ----------------------------------------------------------------------------- D7: DICOM folders
def _write_series(folder, n_slices, uid, *, description, start=0, spacing=2.0, seed=0):
    rng = np.random.default_rng(seed)
    img = sitk.GetImageFromArray(rng.integers(0, 400, (n_slices, 6, 7)).astype(np.int16))
    img.SetSpacing((0.5, 0.5, spacing))
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    for k in range(n_slices):
        sl = img[:, :, k]
        for tag, v in {"0020|000e": uid, "0020|000d": "1.2.826.0.1.3680043.2.1125.1.9",
                       "0008|0018": f"{uid}.{k}", "0020|0032": f"0\\0\\{spacing * k}",
                       "0020|0037": "1\\0\\0\\0\\1\\0", "0020|0013": str(k + 1), "0008|0060": "CT",
                       "0008|103e": description}.items():
            sl.SetMetaData(tag, v)
        writer.SetFileName(str(folder / f"{start + k:03d}.dcm"))
        writer.Execute(sl)
    return img


def test_dicom_folder_reads_the_series_with_most_slices(tmp_path):
    scan_uid, loc_uid = "1.2.826.0.1.3680043.2.1125.1.2", "1.2.826.0.1.3680043.2.1125.1.1"
    _write_series(tmp_path, 3, loc_uid, description="LOCALIZER", spacing=10.0, seed=1)  # found first
    scan = _write_series(tmp_path, 6, scan_uid, description="CTA arterial", start=10)
    vol = read_volume(tmp_path)
    assert vol.shape == (6, 6, 7)
    np.testing.assert_array_equal(vol.array, sitk.GetArrayFromImage(scan))
    info = vol.metadata["dicom"]
    assert info["series_uid"] == scan_uid and info["slices"] == 6 and info["description"] == "CTA arterial"
    assert info["other_series_skipped"] == 1 and info["skipped"] == [{"series_uid": loc_uid, "slices": 3}]
    assert scan_uid in vol.source and "1 other series skipped" in vol.source and "\n" not in vol.source
    # metadata survives with_array (the pipeline's derived volumes)
    assert vol.with_array(vol.array * 0).metadata["dicom"]["series_uid"] == scan_uid


def test_dicom_folder_with_one_series_keeps_its_path_as_source(tmp_path):
    _write_series(tmp_path, 4, "1.2.826.0.1.3680043.2.1125.1.5", description="CTA")
    vol = read_volume(tmp_path)
    assert vol.source == str(tmp_path) and vol.metadata["dicom"]["other_series_skipped"] == 0


def test_dicom_folder_with_two_series_tied_for_most_slices_is_refused(tmp_path):
    u1, u2 = "1.2.826.0.1.3680043.2.1125.1.3", "1.2.826.0.1.3680043.2.1125.1.4"
    _write_series(tmp_path, 4, u1, description="arterial")
    _write_series(tmp_path, 4, u2, description="venous", start=10, seed=2)
    _write_series(tmp_path, 2, "1.2.826.0.1.3680043.2.1125.1.6", description="LOCALIZER", start=20)
    with pytest.raises(VolumeError) as e:
        read_volume(tmp_path)
    msg = _one_line(e)
    assert "2 DICOM series have the most slices" in msg
    assert f"{u1} (4 slices, arterial)" in msg and f"{u2} (4 slices, venous)" in msg
    assert "folder of its own" in msg


def test_dicom_folder_of_single_slice_series_is_refused(tmp_path):
    _write_series(tmp_path, 1, "1.2.826.0.1.3680043.2.1125.1.7", description="SC")
    _write_series(tmp_path, 1, "1.2.826.0.1.3680043.2.1125.1.8", description="SC", start=10)
    with pytest.raises(VolumeError) as e:
        read_volume(tmp_path)
    assert "each of its 2 DICOM series has 1 slice(s); expected a 3-D volume" in _one_line(e)


# ----------------------------------------------------------------------------- D9: directions, messages
def test_rounded_direction_is_orthonormalised_and_recorded():
    vol = Volume(np.zeros((2, 3, 4)), direction=ROUNDED)
    d = vol.direction
    np.testing.assert_allclose(d.T @ d, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(d, ROUNDED, atol=1e-3)
    assert np.linalg.det(d) > 0
    fix = vol.metadata["direction_orthonormalised"]
    assert fix["given"] == ROUNDED and 1e-4 < fix["max_deviation"] < 1e-3
    # a reflection (LPS with a flipped axis) stays a reflection
    flip = np.array(ROUNDED) @ np.diag([1.0, 1.0, -1.0])
    v2 = Volume(np.zeros((2, 3, 4)), direction=flip)
    assert np.linalg.det(v2.direction) < 0 and "direction_orthonormalised" in v2.metadata
    # an exact direction is kept as given, without a note
    v3 = Volume(np.zeros((2, 3, 4)), direction=np.diag([-1.0, -1.0, 1.0]))
    assert v3.metadata == {} and np.array_equal(v3.direction, np.diag([-1.0, -1.0, 1.0]))


@pytest.mark.parametrize("direction", [
    [[1.0, 0.05, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],  # shear (a 3 degree gantry tilt)
    [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]],  # scaled (spacing folded into it)
    [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],  # singular
])
def test_clearly_non_orthonormal_direction_is_refused(direction):
    with pytest.raises(VolumeError) as e:
        Volume(np.zeros((2, 3, 4)), direction=direction, source="v.mhd")
    msg = _one_line(e)
    assert msg.startswith("v.mhd: direction=") and "orthonormal" in msg and f"{DIRECTION_REPAIR_TOL:g}" in msg


@pytest.mark.parametrize("ext", [".mhd", ".npz"])
def test_rounded_direction_in_a_file_is_read(tmp_path, ext):
    arr = np.arange(3 * 4 * 5, dtype=np.float32).reshape(3, 4, 5)
    path = tmp_path / f"v{ext}"
    if ext == ".npz":
        np.savez(path, array=arr, spacing=np.array([0.8, 0.8, 1.5]), direction=np.array(ROUNDED))
    else:
        img = sitk.GetImageFromArray(arr)
        img.SetSpacing((0.8, 0.8, 1.5))
        img.SetDirection([v for row in ROUNDED for v in row])
        sitk.WriteImage(img, str(path))
        head = [ln if not ln.startswith("TransformMatrix") else "TransformMatrix = -0.94 -0.342 0 0.342 -0.94 0 0 0 1"
                for ln in path.read_text().splitlines()]  # as a hand-written header has it
        path.write_text("\n".join(head) + "\n")
    vol = read_volume(path)
    np.testing.assert_allclose(vol.direction, ROUNDED, atol=1e-3)
    np.testing.assert_allclose(vol.direction.T @ vol.direction, np.eye(3), atol=1e-12)
    assert "direction_orthonormalised" in vol.metadata
    write_volume(vol, tmp_path / "back.nii.gz")  # and it can be written again
    np.testing.assert_allclose(read_volume(tmp_path / "back.nii.gz").direction, vol.direction, atol=1e-5)


@pytest.mark.parametrize("name, expect", [
    ("params.toml", "not a volume format SimpleITK can read (.toml); expected .nii/.nii.gz/.nrrd/.mha/.mhd/.npz "
                    "or a DICOM folder"),
    ("noext", "not a volume format SimpleITK can read (no extension)"),
    ("fake.mha", "no SimpleITK reader accepts this .mha file"),
])
def test_unreadable_file_is_one_clean_line(tmp_path, name, expect):
    path = tmp_path / name
    path.write_text("[levelset]\niterations = 5\n")
    with pytest.raises(VolumeError) as e:
        read_volume(path)
    msg = _one_line(e)
    assert msg.startswith(f"{path}: ") and expect in msg
    assert "sitk" not in msg.lower() and ".cxx" not in msg and "Exception thrown" not in msg


# ----------------------------------------------------------------------------- D11: radius warnings
def test_radius_estimate_is_silent_where_no_ray_finds_an_edge():
    """Centerline points in an empty mask (padding, a cut): every ray is NaN, the inscribed
    radius is kept, and numpy's 'All-NaN slice' RuntimeWarning is not shown."""
    from recon.examples import straight_tube
    from recon.radius import RadiusParams, estimate_radii

    g = straight_tube(length=10.0, radius=1.5, n=12)
    vol = Volume(np.zeros((12, 12, 16), np.float32), spacing=(1.0, 1.0, 1.0), origin=(-3.0, -6.0, -6.0))
    mask = np.zeros(vol.shape, np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = estimate_radii(g, mask, vol, RadiusParams(device="cpu"))
    b = next(iter(out.branches.values()))
    assert b.attrs["radius_fallback"] == len(b.points)
    np.testing.assert_allclose(b.radii, 1.5)
