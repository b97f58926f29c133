"""Volume I/O and the ITK/LPS coordinate convention (recon.volume)."""

import gzip
import subprocess
import sys

import numpy as np
import pytest
import SimpleITK as sitk

from recon.errors import VolumeError
from recon.volume import Volume, read_volume, validate_volume, write_volume

ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([-1.0, 1.0, 1.0])


def _image(direction=ROT):
    rng = np.random.default_rng(3)
    arr = rng.normal(100, 20, size=(7, 9, 11)).astype(np.float32)
    return Volume(arr, spacing=(0.6, 0.7, 1.25), origin=(-12.5, 3.0, 40.0), direction=direction)


@pytest.mark.parametrize("ext", [".nii.gz", ".nii", ".nrrd", ".mha", ".mhd", ".npz"])
def test_roundtrip_keeps_grid_and_physical_points(tmp_path, ext):
    vol = _image()
    path = tmp_path / f"v{ext}"
    write_volume(vol, path)
    back = read_volume(path)
    assert back.shape == vol.shape
    np.testing.assert_allclose(back.array, vol.array, rtol=1e-6)
    np.testing.assert_allclose(back.spacing, vol.spacing, rtol=1e-6)
    np.testing.assert_allclose(back.origin, vol.origin, atol=1e-5)
    np.testing.assert_allclose(back.direction, vol.direction, atol=1e-5)


def test_index_to_physical_is_sitk_transform_index_to_physical_point():
    vol = _image()
    img = vol.to_sitk()
    rng = np.random.default_rng(0)
    for idx in rng.integers(0, 7, size=(20, 3)):
        want = img.TransformIndexToPhysicalPoint([int(v) for v in idx])
        np.testing.assert_allclose(vol.index_to_physical(idx), want, atol=1e-9)
    cont = rng.random((5, 3)) * 6
    for c in cont:
        want = img.TransformContinuousIndexToPhysicalPoint([float(v) for v in c])
        np.testing.assert_allclose(vol.index_to_physical(c), want, atol=1e-9)
        np.testing.assert_allclose(vol.physical_to_index(want), c, atol=1e-9)
    # (z, y, x) helpers agree with the (x, y, z) ones
    np.testing.assert_allclose(vol.zyx_to_physical(cont[:, ::-1]), vol.index_to_physical(cont))


def test_vmtk_aorta_header(shared_data):
    vol = read_volume(shared_data / "vmtk-aorta" / "aorta.mha")
    assert vol.shape == (34, 393, 157)
    np.testing.assert_allclose(vol.spacing, [0.8789, 0.8789, 1.5], atol=1e-3)
    np.testing.assert_allclose(vol.direction, np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_allclose(vol.origin, [-156.445, -24.609, 0.0], atol=1e-3)
    img = sitk.ReadImage(str(shared_data / "vmtk-aorta" / "aorta.mha"))
    np.testing.assert_allclose(vol.index_to_physical([156, 392, 33]),
                               img.TransformIndexToPhysicalPoint([156, 392, 33]), atol=1e-6)


def test_dicom_folder(tmp_path):
    vol = Volume((np.arange(5 * 6 * 7).reshape(5, 6, 7) % 50).astype(np.int16), spacing=(0.5, 0.5, 2.0),
                 origin=(1.0, 2.0, 3.0))
    img = vol.to_sitk()
    folder = tmp_path / "dcm"
    folder.mkdir()
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    series_uid = "1.2.826.0.1.3680043.2.1125.1.42"
    for k in range(img.GetDepth()):
        sl = img[:, :, k]
        sl.SetMetaData("0020|000e", series_uid)
        sl.SetMetaData("0020|0032", "\\".join(str(v) for v in img.TransformIndexToPhysicalPoint((0, 0, k))))
        sl.SetMetaData("0020|0013", str(k))
        sl.SetMetaData("0020|0037", "1\\0\\0\\0\\1\\0")
        sl.SetMetaData("0018|0050", "2.0")
        sl.SetMetaData("0008|0060", "CT")
        writer.SetFileName(str(folder / f"s{k:03d}.dcm"))
        writer.Execute(sl)
    back = read_volume(folder)
    assert back.shape == (5, 6, 7)
    np.testing.assert_allclose(back.array, vol.array)
    np.testing.assert_allclose(back.spacing, [0.5, 0.5, 2.0], atol=1e-4)
    np.testing.assert_allclose(back.origin, [1.0, 2.0, 3.0], atol=1e-4)


# ----------------------------------------------------------------------------- bad input
def _one_line(err: VolumeError) -> str:
    msg = str(err)
    assert "\n" not in msg and msg
    return msg


def test_truncated_file(tmp_path):
    vol = _image(None)
    good = tmp_path / "v.nii.gz"
    write_volume(vol, good)
    data = good.read_bytes()
    bad = tmp_path / "cut.nii.gz"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(VolumeError) as e:
        read_volume(bad)
    assert "cut.nii.gz" in _one_line(e.value)


def test_truncated_mha_raw_data(tmp_path):
    vol = _image(None)
    good = tmp_path / "v.mha"
    sitk.WriteImage(vol.to_sitk(), str(good), False)
    data = good.read_bytes()
    bad = tmp_path / "cut.mha"
    bad.write_bytes(data[:-500])
    with pytest.raises(VolumeError):
        read_volume(bad)


def test_garbage_and_empty_and_missing(tmp_path):
    g = tmp_path / "g.nii"
    g.write_bytes(b"this is not an image" * 10)
    with pytest.raises(VolumeError):
        read_volume(g)
    e = tmp_path / "e.mha"
    e.write_bytes(b"")
    with pytest.raises(VolumeError, match="empty"):
        read_volume(e)
    with pytest.raises(VolumeError, match="no such"):
        read_volume(tmp_path / "missing.nii.gz")
    d = tmp_path / "emptydir"
    d.mkdir()
    with pytest.raises(VolumeError, match="DICOM"):
        read_volume(d)
    z = tmp_path / "bad.npz"
    z.write_bytes(gzip.compress(b"xx"))
    with pytest.raises(VolumeError):
        read_volume(z)


def test_not_3d(tmp_path):
    p = tmp_path / "flat.nii.gz"
    sitk.WriteImage(sitk.GetImageFromArray(np.random.rand(20, 30).astype(np.float32)), str(p))
    with pytest.raises(VolumeError, match="3-D"):
        read_volume(p)
    q = tmp_path / "flat.npz"
    np.savez(q, array=np.zeros((4, 5)), spacing=np.ones(3))
    with pytest.raises(VolumeError, match="3-D"):
        read_volume(q)
    with pytest.raises(VolumeError, match="3-D"):
        validate_volume(Volume(np.zeros((3, 4)) + np.arange(4)))


def test_nan_inf_and_constant(tmp_path):
    a = np.random.default_rng(0).random((6, 6, 6)).astype(np.float32)
    a[2, 3, 4] = np.nan
    with pytest.raises(VolumeError, match="NaN or Inf") as e:
        validate_volume(Volume(a))
    assert "(2, 3, 4)" in str(e.value)
    a[2, 3, 4] = np.inf
    p = tmp_path / "inf.mha"  # (ITK's NIfTI writer stores Inf as 0)
    write_volume(Volume(a), p)
    with pytest.raises(VolumeError, match="NaN or Inf"):
        read_volume(p)
    with pytest.raises(VolumeError, match="constant"):
        validate_volume(Volume(np.full((5, 5, 5), 7.0)))


def test_bad_geometry():
    with pytest.raises(VolumeError, match="spacing"):
        Volume(np.zeros((3, 3, 3)), spacing=(1, 0, 1))
    with pytest.raises(VolumeError, match="direction"):
        Volume(np.zeros((3, 3, 3)), direction=np.ones((3, 3)))
    with pytest.raises(VolumeError, match="spacing"):
        Volume(np.zeros((3, 3, 3)), spacing=(1, 2))


def test_npz_without_spacing(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, array=np.random.rand(4, 4, 4))
    with pytest.raises(VolumeError, match="spacing"):
        read_volume(p)


def test_import_recon_stays_light():
    code = "import sys, recon.volume; print(any(m in sys.modules for m in ('SimpleITK', 'warp')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_public_api_is_exported_lazily():
    """``recon`` exports the pipeline's API; importing it loads none of the heavy libraries."""
    import subprocess

    code = ("import sys, recon; heavy = [m for m in ('scipy', 'skimage', 'SimpleITK', 'warp', 'vtk', 'trimesh') "
            "if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", out.stdout
    import recon
    from recon.reconstruct import ReconstructParams, reconstruct
    from recon.volume import Volume, read_volume

    assert (recon.Volume, recon.read_volume, recon.reconstruct, recon.ReconstructParams) == (
        Volume, read_volume, reconstruct, ReconstructParams)
    for name in recon.__all__:
        assert getattr(recon, name) is not None
    import recon.clean
    import recon.enhance

    assert recon.clean.CleanParams is recon.CleanParams and recon.enhance.EnhanceParams is recon.EnhanceParams
    with pytest.raises(AttributeError):
        recon.not_a_name  # noqa: B018
