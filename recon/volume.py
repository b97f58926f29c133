"""Scan volumes: a voxel array with the ITK/LPS affine that places it in millimetres.

One coordinate story, used everywhere in :mod:`recon`:

* ``Volume.array`` is a numpy array indexed ``(z, y, x)`` (the order SimpleITK's
  ``GetArrayFromImage`` returns);
* ``spacing``, ``origin`` and the columns of ``direction`` are in ITK's ``(x, y, z)``
  order, millimetres;
* the physical point of the voxel with index ``(i, j, k)`` = ``(x, y, z)`` is
  ``origin + direction @ (index * spacing)``, exactly SimpleITK's
  ``TransformIndexToPhysicalPoint`` (ITK's LPS patient coordinates). Every graph and
  mesh that :mod:`recon` makes from a volume is in these millimetres.

Readers: NIfTI (``.nii``, ``.nii.gz``), NRRD (``.nrrd``, ``.nhdr``), MetaImage
(``.mha``, ``.mhd``), any other single file SimpleITK reads, a DICOM folder (its
series with the most slices), and ``.npz`` archives with ``array`` (``(z, y, x)``),
``spacing`` (``(3,)``, x y z, mm) and optional ``origin`` (``(3,)``, mm) and ``direction``
(``(3, 3)`` or ``(9,)`` row-major). Everything a reader gets is checked by
:func:`validate_volume`; problems raise :class:`~recon.errors.VolumeError` with
one line that names the file and what was expected.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import VolumeError

__all__ = ["Volume", "read_volume", "write_volume", "validate_volume", "DIRECTION_REPAIR_TOL", "READ_SUFFIXES",
           "WRITE_SUFFIXES", "volume_suffix"]

#: Largest ``max |D^T D - I|`` of a direction matrix that :class:`Volume` orthonormalises
#: instead of refusing. Cosines rounded to 3 decimals (entry errors <= 5e-4) deviate by
#: at most ~2e-3 (2 * sqrt(3) * 5e-4), so 1e-2 leaves a margin (and covers most 2-decimal
#: roundings); the polar correction moves an axis by about half the deviation (<= 0.3
#: degree), no more than the header is already off. A sheared (CT gantry tilt of a degree
#: or more: sin(1 deg) = 0.017) or scaled matrix deviates by more and is refused.
DIRECTION_REPAIR_TOL = 1e-2


@dataclass(frozen=True, eq=False)
class Volume:
    """A 3-D scalar image placed in physical space.

    Attributes
    ----------
    array : (nz, ny, nx) ndarray
        Voxel values, indexed ``(z, y, x)``. Not copied; never modified by recon.
    spacing : (3,) float64, mm
        Voxel size along index axes x, y, z.
    origin : (3,) float64, mm
        Physical position of voxel ``(0, 0, 0)``.
    direction : (3, 3) float64
        Orthonormal matrix whose column ``c`` is the physical direction of index axis ``c`` (x, y, z).
    source : str
        Where the volume came from (a path or ``"array"``), for messages.
    metadata : dict
        What a reader chose or corrected, for reports: ``"dicom"`` (the series read when a
        folder holds several) and ``"direction_orthonormalised"`` (see below). Empty by default.

    Notes
    -----
    A direction that is orthonormal only to about 1e-2 (``max |D^T D - I|`` below
    :data:`DIRECTION_REPAIR_TOL`, e.g. cosines rounded to 3 decimals in a ``.mhd`` or
    ``.npz`` header) is replaced by the nearest orthogonal matrix (polar factor
    ``U V^T`` of its SVD, which keeps the sign of the determinant) and the correction is
    recorded in ``metadata["direction_orthonormalised"]``; a larger deviation (shear,
    gantry tilt, scaled axes) is refused.
    """

    array: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    source: str = "array"
    metadata: dict = None

    def __init__(self, array, spacing=(1.0, 1.0, 1.0), origin=(0.0, 0.0, 0.0), direction=None,
                 source: str = "array", metadata: dict | None = None):
        arr = np.asarray(array)
        sp = np.asarray(spacing, dtype=np.float64).reshape(-1)
        org = np.asarray(origin, dtype=np.float64).reshape(-1)
        d = np.eye(3) if direction is None else np.asarray(direction, dtype=np.float64)
        if d.size == 9:
            d = d.reshape(3, 3)
        if sp.shape != (3,) or not np.all(np.isfinite(sp)) or np.any(sp <= 0):
            raise VolumeError(f"{source}: spacing={sp.tolist()} must be 3 positive finite numbers (mm, x y z)")
        if org.shape != (3,) or not np.all(np.isfinite(org)):
            raise VolumeError(f"{source}: origin={org.tolist()} must be 3 finite numbers (mm, x y z)")
        meta = dict(metadata or {})
        if d.shape != (3, 3) or not np.all(np.isfinite(d)):
            raise VolumeError(f"{source}: direction={d.tolist()} must be an orthonormal 3x3 matrix")
        dev = float(np.abs(d.T @ d - np.eye(3)).max())
        if dev > 1e-4:
            if dev > DIRECTION_REPAIR_TOL:
                raise VolumeError(f"{source}: direction={d.tolist()} must be an orthonormal 3x3 matrix "
                                  f"(max |D^T D - I| = {dev:.3g}; up to {DIRECTION_REPAIR_TOL:g} is corrected)")
            u, _s, vt = np.linalg.svd(d)
            fixed = u @ vt  # nearest orthogonal matrix (Frobenius); det keeps the sign of det(d)
            meta["direction_orthonormalised"] = {
                "given": [[round(float(v), 6) for v in row] for row in d],
                "max_deviation": round(dev, 6),
                "max_change": round(float(np.abs(fixed - d).max()), 6)}
            d = fixed
        object.__setattr__(self, "array", arr)
        object.__setattr__(self, "spacing", sp)
        object.__setattr__(self, "origin", org)
        object.__setattr__(self, "direction", d)
        object.__setattr__(self, "source", str(source))
        object.__setattr__(self, "metadata", meta)

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int, int]:
        """Array shape ``(nz, ny, nx)``."""
        return tuple(self.array.shape)

    @property
    def spacing_zyx(self) -> np.ndarray:
        """Spacing in array-axis order ``(z, y, x)``, mm (for scipy.ndimage / skimage)."""
        return self.spacing[::-1].copy()

    @property
    def affine(self) -> np.ndarray:
        """(4, 4) float64 mapping homogeneous index ``(x, y, z, 1)`` to physical mm."""
        a = np.eye(4)
        a[:3, :3] = self.direction * self.spacing[None, :]
        a[:3, 3] = self.origin
        return a

    def index_to_physical(self, index_xyz) -> np.ndarray:
        """Physical points of continuous indices.

        Parameters
        ----------
        index_xyz : (..., 3) float
            Continuous indices in ITK order (x, y, z).

        Returns
        -------
        (..., 3) float64, mm
            ``origin + direction @ (index * spacing)``.
        """
        idx = np.asarray(index_xyz, dtype=np.float64)
        return (idx * self.spacing) @ self.direction.T + self.origin

    def zyx_to_physical(self, index_zyx) -> np.ndarray:
        """Physical points of continuous array indices in ``(z, y, x)`` order, ``(..., 3)`` mm."""
        return self.index_to_physical(np.asarray(index_zyx, dtype=np.float64)[..., ::-1])

    def physical_to_index(self, points) -> np.ndarray:
        """Continuous ITK indices ``(..., 3)`` (x, y, z) of physical points ``(..., 3)`` mm."""
        p = np.asarray(points, dtype=np.float64) - self.origin
        return (p @ self.direction) / self.spacing

    def physical_to_zyx(self, points) -> np.ndarray:
        """Continuous array indices ``(..., 3)`` in ``(z, y, x)`` order of physical points (mm)."""
        return self.physical_to_index(points)[..., ::-1]

    def vector_to_zyx(self, vectors) -> np.ndarray:
        """Physical direction vectors (mm) expressed in array-index units, ``(z, y, x)`` order."""
        v = np.asarray(vectors, dtype=np.float64)
        return ((v @ self.direction) / self.spacing)[..., ::-1]

    def with_array(self, array, source: str | None = None) -> "Volume":
        """A volume on the same grid holding ``array`` (same shape)."""
        array = np.asarray(array)
        if array.shape != self.array.shape:
            raise VolumeError(f"{self.source}: new array shape {array.shape} differs from {self.array.shape}")
        return Volume(array, self.spacing, self.origin, self.direction, source or self.source, self.metadata)

    def in_mm(self, units: str = "mm") -> "Volume":
        """The same volume with a header written in ``units`` (``um``, ``mm``, ``cm``, ``m``)
        converted to millimetres: spacing and origin scaled, the array shared (not copied).
        ``metadata["header_units"]`` records a conversion. All Vascular Model Repository and
        SimVascular data is in cm."""
        from .units import to_mm_factor

        f = to_mm_factor(units)
        if f == 1.0:
            return self
        meta = {**(self.metadata or {}), "header_units": str(units).strip().lower()}
        return Volume(self.array, self.spacing * f, self.origin * f, self.direction, self.source, meta)

    # ------------------------------------------------------------------ SimpleITK
    def to_sitk(self):
        """The volume as a ``SimpleITK.Image`` (copies the array)."""
        import SimpleITK as sitk

        img = sitk.GetImageFromArray(np.ascontiguousarray(self.array))
        img.SetSpacing([float(v) for v in self.spacing])
        img.SetOrigin([float(v) for v in self.origin])
        img.SetDirection([float(v) for v in self.direction.reshape(-1)])
        return img

    @classmethod
    def from_sitk(cls, image, source: str = "sitk") -> "Volume":
        """Wrap a 3-D scalar ``SimpleITK.Image`` (the array is copied out of ITK)."""
        import SimpleITK as sitk

        if image.GetDimension() != 3:
            raise VolumeError(f"{source}: image has {image.GetDimension()} dimensions; expected a 3-D volume")
        if image.GetNumberOfComponentsPerPixel() != 1:
            raise VolumeError(f"{source}: image has {image.GetNumberOfComponentsPerPixel()} components per "
                              "voxel; expected a scalar (grey-level) volume")
        arr = sitk.GetArrayFromImage(image)
        return cls(arr, image.GetSpacing(), image.GetOrigin(), np.array(image.GetDirection()).reshape(3, 3),
                   source=source)

    def __repr__(self) -> str:
        return (f"Volume(shape={self.shape} (z,y,x), dtype={self.array.dtype}, spacing={self.spacing.round(4).tolist()} mm, "
                f"source={self.source!r})")


# --------------------------------------------------------------------------- validation
def validate_volume(volume: Volume, *, min_size: int = 2) -> Volume:
    """Check that a volume can be processed; returns it.

    Raises :class:`VolumeError` when the array is not 3-D, has fewer than
    ``min_size`` voxels along an axis, is not numeric, holds NaN or Inf voxels, or
    is constant (nothing to segment).
    """
    a = volume.array
    src = volume.source
    if a.ndim != 3:
        raise VolumeError(f"{src}: array has shape {a.shape} ({a.ndim}-D); expected a 3-D volume (z, y, x)")
    if min(a.shape) < min_size:
        raise VolumeError(f"{src}: volume shape {a.shape} is too small; expected at least {min_size} voxels per axis")
    if a.dtype == bool:
        pass
    elif not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise VolumeError(f"{src}: voxel type {a.dtype} is not numeric; expected integers or floats")
    if np.issubdtype(a.dtype, np.floating):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        if bad:
            first = tuple(int(v) for v in np.argwhere(~np.isfinite(a))[0])
            raise VolumeError(f"{src}: {bad} voxel(s) are NaN or Inf (first at (z, y, x) = {first}); "
                              "expected finite intensities")
    lo, hi = a.min(), a.max()
    if lo == hi:
        raise VolumeError(f"{src}: volume is constant (every voxel = {float(lo):g}); nothing to segment")
    return volume


# --------------------------------------------------------------------------- reading
# The one registry of volume file formats (besides a DICOM series folder):
#: what :func:`read_volume` reads (SimpleITK's image files and our ``.npz``)
READ_SUFFIXES = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd", ".dcm", ".vtk", ".img", ".hdr",
                 ".tif", ".tiff", ".npz")
#: what :func:`write_volume` writes with its geometry
WRITE_SUFFIXES = (".nii.gz", ".nii", ".mha", ".nrrd", ".npz")
_SITK_FILE_EXT = tuple(e for e in READ_SUFFIXES if e != ".npz")


def volume_suffix(path, *, write: bool = False) -> str | None:
    """The volume format suffix ``path`` ends with (``.nii.gz`` before ``.gz``), or None."""
    name = str(path).lower()
    return next((e for e in sorted(WRITE_SUFFIXES if write else READ_SUFFIXES, key=len, reverse=True)
                 if name.endswith(e)), None)


def read_volume(path, *, units: str = "mm", validate: bool = True) -> Volume:
    """Read a volume from a file or a DICOM series folder.

    Parameters
    ----------
    path : str or Path
        ``.nii``/``.nii.gz``, ``.nrrd``, ``.mha``/``.mhd``, ``.npz`` or a DICOM folder
        (of several series, the one with the most slices; the series read and those
        skipped are recorded in ``metadata["dicom"]`` and, when some are skipped, in
        ``source``; a tie for the most slices is refused).
    units : str
        Length unit of the file's header (``um``, ``mm``, ``cm``, ``m``; default ``mm``): the
        volume returned is in millimetres (:meth:`Volume.in_mm`).
    validate : bool
        Run :func:`validate_volume` (default).

    Returns
    -------
    Volume
    """
    from .units import to_mm_factor

    to_mm_factor(units)  # an unknown unit is refused before the file is read
    path = Path(path)
    if not path.exists():
        raise VolumeError(f"{path}: no such file or folder")
    if path.is_dir():
        vol = _read_dicom_dir(path)
    elif path.name.lower().endswith(".npz"):
        vol = _read_npz(path)
    else:
        vol = _read_sitk_file(path)
    vol = vol.in_mm(units)
    return validate_volume(vol) if validate else vol


def _sitk_message(e: Exception, captured=()) -> str:
    """One line from an ITK exception (and what ITK printed while failing)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    msg = None
    for ln in lines:
        if "Description:" in ln:
            msg = ln.split("Description:", 1)[1].strip()
            break
        if "ITK ERROR" in ln:
            msg = ln.split("): ", 1)[1].strip() if "): " in ln else ln
            break
    if msg is None:
        msg = next((ln for ln in reversed(lines) if not ln.startswith(("sitk::ERROR", "/"))),
                   lines[-1] if lines else type(e).__name__)
    extra = [c for c in captured if c]
    if extra:
        msg = f"{msg}; {extra[0].rstrip(':')}"
    return msg


@contextlib.contextmanager
def _quiet_stderr():
    """Capture what C++ libraries print straight to file descriptor 2 (ITK's MetaIO does).

    Yields a list that receives the captured text's non-empty lines, for error messages.
    """
    import tempfile

    lines: list[str] = []
    try:
        sys.stderr.flush()
    except (AttributeError, ValueError, OSError):
        pass
    saved = os.dup(2)
    with tempfile.TemporaryFile() as buf:
        os.dup2(buf.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            buf.seek(0)
            lines.extend(ln.strip() for ln in buf.read().decode("utf-8", "replace").splitlines() if ln.strip())


def _gzip_payload_size(path: Path) -> int:
    """Decompressed size of a gzip file; raises VolumeError when the stream is truncated or corrupt."""
    import gzip
    import zlib

    n = 0
    try:
        with gzip.open(path, "rb") as f:
            while True:
                chunk = f.read(1 << 22)
                if not chunk:
                    break
                n += len(chunk)
    except (EOFError, OSError, zlib.error) as e:
        raise VolumeError(f"{path}: compressed data is truncated or corrupt ({e})") from None
    return n


def _check_nifti_complete(path: Path) -> None:
    """ITK reads a short NIfTI file without complaint; check the data size against the header."""
    import gzip
    import struct

    gz = path.name.lower().endswith(".gz")
    size = _gzip_payload_size(path) if gz else path.stat().st_size
    opener = gzip.open if gz else open
    with opener(path, "rb") as f:
        head = f.read(540)
    if len(head) < 348:
        raise VolumeError(f"{path}: NIfTI header is truncated ({len(head)} bytes)")
    for endian in "<>":
        hdr_size = struct.unpack(endian + "i", head[:4])[0]
        if hdr_size == 348:
            dims = struct.unpack(endian + "8h", head[40:56])
            bitpix = struct.unpack(endian + "h", head[72:74])[0]
            offset = int(struct.unpack(endian + "f", head[108:112])[0])
            break
        if hdr_size == 540 and len(head) >= 540:
            bitpix = struct.unpack(endian + "h", head[14:16])[0]
            dims = struct.unpack(endian + "8q", head[16:80])
            offset = int(struct.unpack(endian + "q", head[168:176])[0])
            break
    else:
        return  # not a NIfTI-1/2 single file (e.g. .hdr/.img pair); leave it to ITK
    ndim = max(0, min(int(dims[0]), 7))
    nvox = int(np.prod([max(int(d), 1) for d in dims[1:1 + ndim]]))
    need = max(offset, 348) + nvox * max(int(bitpix), 1) // 8
    if size < need:
        raise VolumeError(f"{path}: file is truncated ({size} bytes of voxel data and header, "
                          f"the header announces {need})")


def _no_reader_message(path: Path) -> str:
    """One line for a file that no SimpleITK ImageIO accepts (a text file, a wrong extension, ...)."""
    name = path.name.lower()
    ext = next((e for e in _SITK_FILE_EXT if name.endswith(e)), None)
    expected = "expected .nii/.nii.gz/.nrrd/.mha/.mhd/.npz or a DICOM folder"
    if ext is not None:
        return f"{path}: no SimpleITK reader accepts this {ext} file (corrupt, or not really {ext})"
    suffix = "".join(path.suffixes[-2:]) if name.endswith(".gz") else path.suffix
    return f"{path}: not a volume format SimpleITK can read ({suffix or 'no extension'}); {expected}"


def _read_sitk_file(path: Path) -> Volume:
    import SimpleITK as sitk

    if path.stat().st_size == 0:
        raise VolumeError(f"{path}: file is empty")
    name = path.name.lower()
    if name.endswith((".nii", ".nii.gz")):
        _check_nifti_complete(path)
    elif name.endswith(".gz"):
        _gzip_payload_size(path)
    captured: list[str] = []
    try:
        with _quiet_stderr() as captured:
            reader = sitk.ImageFileReader()
            reader.SetFileName(str(path))
            reader.ReadImageInformation()
            dim = reader.GetDimension()
            size = reader.GetSize()
            if dim != 3 and not (dim == 4 and size[3] == 1):
                raise VolumeError(f"{path}: image has {dim} dimensions (size {list(size)}); expected a 3-D volume")
            img = reader.Execute()
    except VolumeError:
        raise
    except RuntimeError as e:
        if "Unable to determine ImageIO reader" in str(e):
            raise VolumeError(_no_reader_message(path)) from None
        raise VolumeError(f"{path}: cannot read volume ({_sitk_message(e, captured)})") from None
    if img.GetDimension() == 4:
        img = img[:, :, :, 0]
    if img.GetDimension() == 3 and 1 in img.GetSize() and min(img.GetSize()) == 1 and sum(
            s > 1 for s in img.GetSize()) < 3:
        raise VolumeError(f"{path}: image size {list(img.GetSize())} is a single slice; expected a 3-D volume")
    return Volume.from_sitk(img, source=str(path))


def _series_description(first_file: str) -> str:
    """SeriesDescription (0008,103E) of a DICOM file, '' when absent or unreadable."""
    import SimpleITK as sitk

    try:
        with _quiet_stderr():
            r = sitk.ImageFileReader()
            r.SetFileName(first_file)
            r.ReadImageInformation()
            return r.GetMetaData("0008|103e").strip() if r.HasMetaDataKey("0008|103e") else ""
    except RuntimeError:
        return ""


def _read_dicom_dir(path: Path) -> Volume:
    """The DICOM series of a folder; of several, the one with the most slices.

    A localizer or a dose report next to the scan is then skipped, and recorded in
    ``metadata["dicom"]`` and the volume's source. Two or more series tied for the most
    slices (two phases or reconstructions of one scan) are refused: which one is meant is
    the user's call.
    """
    import SimpleITK as sitk

    captured: list[str] = []
    try:
        with _quiet_stderr() as captured:  # GDCM warns on fd 2 when it finds no series
            series = list(sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(path)))
            files = {uid: sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(path), uid) for uid in series}
    except RuntimeError as e:
        raise VolumeError(f"{path}: cannot scan folder for DICOM ({_sitk_message(e, captured)})") from None
    if not series:
        raise VolumeError(f"{path}: folder holds no DICOM series; expected a volume file or a DICOM folder")
    most = max(len(f) for f in files.values())
    best = [uid for uid in series if len(files[uid]) == most]
    if most < 2:
        which = f"DICOM series {best[0]} has" if len(series) == 1 else f"each of its {len(series)} DICOM series has"
        raise VolumeError(f"{path}: {which} {most} slice(s); expected a 3-D volume")
    if len(best) > 1:
        def label(uid):
            d = _series_description(files[uid][0])
            return f"{uid} ({most} slices{', ' + d if d else ''})"

        listed = "; ".join(label(uid) for uid in sorted(best)[:5]) + ("; ..." if len(best) > 5 else "")
        raise VolumeError(f"{path}: {len(best)} DICOM series have the most slices: {listed}; "
                          "put the one to reconstruct in a folder of its own")
    uid = best[0]
    others = sorted((u for u in series if u != uid), key=lambda u: (-len(files[u]), u))
    info = {"series_uid": uid, "slices": most, "description": _series_description(files[uid][0]),
            "other_series_skipped": len(others),
            "skipped": [{"series_uid": u, "slices": len(files[u])} for u in others]}
    source = str(path)
    if others:
        desc = f" ({info['description']})" if info["description"] else ""
        source = (f"{path} [DICOM series {uid}{desc}, {most} slices; {len(others)} other series skipped: "
                  + ", ".join(f"{u} ({len(files[u])} slices)" for u in others[:3])
                  + (", ..." if len(others) > 3 else "") + "]")
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(files[uid])
    try:
        with _quiet_stderr() as captured:
            img = reader.Execute()
    except RuntimeError as e:
        raise VolumeError(f"{source}: cannot read DICOM series ({_sitk_message(e, captured)})") from None
    vol = Volume.from_sitk(img, source=source)
    return Volume(vol.array, vol.spacing, vol.origin, vol.direction, source, {**vol.metadata, "dicom": info})


def _read_npz(path: Path) -> Volume:
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            key = next((k for k in ("array", "image", "volume", "data") if k in keys), None)
            if key is None:
                raise VolumeError(f"{path}: .npz has arrays {sorted(keys)}; expected 'array' (z, y, x) "
                                  "and 'spacing' (x, y, z mm)")
            if "spacing" not in keys:
                raise VolumeError(f"{path}: .npz has no 'spacing' array; expected spacing (x, y, z) in mm")
            arr = z[key]
            spacing = z["spacing"]
            origin = z["origin"] if "origin" in keys else np.zeros(3)
            direction = z["direction"] if "direction" in keys else None
    except VolumeError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise VolumeError(f"{path}: cannot read .npz ({type(e).__name__}: {e})") from None
    if arr.ndim != 3:
        raise VolumeError(f"{path}: array has shape {arr.shape} ({arr.ndim}-D); expected a 3-D volume (z, y, x)")
    return Volume(arr, spacing, origin, direction, source=str(path))


# --------------------------------------------------------------------------- writing
def write_volume(volume: Volume, path) -> None:
    """Write a volume (``.npz`` by numpy, anything else by SimpleITK), through a temporary name."""
    path = Path(path)
    name = path.name.lower()
    tmp = path.with_name(f".tmp{os.getpid()}.{path.name}")
    try:
        if name.endswith(".npz"):
            with open(tmp, "wb") as f:
                np.savez_compressed(f, array=volume.array, spacing=volume.spacing, origin=volume.origin,
                                    direction=volume.direction)
        else:
            import SimpleITK as sitk

            sitk.WriteImage(volume.to_sitk(), str(tmp), True)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
